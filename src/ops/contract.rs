//! The Rust side of the interface between an op and its WGSL kernels, declared once per entry
//! point next to the op and used to build its dispatches.
//!
//! A kernel's uniform block is a struct defined with [`uniform_struct!`], which records each
//! field's name, offset, size and scalar kind from the Rust type itself (`offset_of!`,
//! `size_of`), so the table cannot drift from the struct. A [`Kernel`] names a shader file, an
//! entry point, its uniform type and the access of each storage binding; ops build their
//! dispatches from it ([`Kernel::dispatch`]), so the binding kinds the pipeline layout gets are
//! the declared ones. `tests/contract.rs` reflects every WGSL entry point with naga and checks it
//! against these declarations ([`super::kernels`]), so a field added on one side only, a wrong
//! order or a binding of the wrong access fails there rather than at run time or silently.

use std::marker::PhantomData;

use super::Dispatch;
use crate::gpu::BindingKind;
use crate::tensor::DType;

/// The scalar a uniform member is made of (a vector or array member counts by its elements).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ScalarKind {
    U32,
    I32,
    F32,
}

/// The type of one uniform member as the Rust side lays it out.
#[derive(Debug, Clone, Copy)]
pub enum UniformType {
    /// A scalar, or a vector or array of one scalar kind, `size` bytes in all. A Rust `[u32; 8]`
    /// stands for WGSL `array<vec4<u32>, 2>` as well as for eight scalars: only the bytes and the
    /// scalar kind have to agree.
    Plain { scalar: ScalarKind, size: usize },
    /// A nested struct, compared member by member.
    Struct(&'static UniformStruct),
}

impl UniformType {
    pub fn size(&self) -> usize {
        match self {
            UniformType::Plain { size, .. } => *size,
            UniformType::Struct(s) => s.size,
        }
    }
}

#[derive(Debug, Clone, Copy)]
pub struct UniformMember {
    pub name: &'static str,
    pub offset: usize,
    pub ty: UniformType,
}

/// The layout of a `#[repr(C)]` uniform struct: its Rust name, size and members in order.
#[derive(Debug, Clone, Copy)]
pub struct UniformStruct {
    pub name: &'static str,
    pub size: usize,
    pub members: &'static [UniformMember],
}

/// A type that may appear in a uniform block, with its layout.
pub trait Uniform: bytemuck::Pod {
    const TYPE: UniformType;
}

/// A struct bound as a kernel's whole uniform block (binding 0); defined by [`uniform_struct!`].
pub trait UniformBlock: Uniform {
    const LAYOUT: &'static UniformStruct;
}

macro_rules! plain_uniform {
    ($($ty:ty => $kind:ident),*) => {
        $(
            impl Uniform for $ty {
                const TYPE: UniformType = UniformType::Plain {
                    scalar: ScalarKind::$kind,
                    size: size_of::<$ty>(),
                };
            }
            impl<const N: usize> Uniform for [$ty; N] {
                const TYPE: UniformType = UniformType::Plain {
                    scalar: ScalarKind::$kind,
                    size: size_of::<[$ty; N]>(),
                };
            }
        )*
    };
}

plain_uniform!(u32 => U32, i32 => I32, f32 => F32);

/// Defines a `#[repr(C)]` uniform struct and its [`UniformBlock`] layout table in one place.
/// Field names must be the WGSL member names, padding included, so the contract test can match
/// them one to one.
macro_rules! uniform_struct {
    (
        $(#[$attr:meta])*
        $vis:vis struct $name:ident {
            $($(#[$field_attr:meta])* $field:ident: $ty:ty),* $(,)?
        }
    ) => {
        $(#[$attr])*
        #[repr(C)]
        #[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
        $vis struct $name {
            $($(#[$field_attr])* $field: $ty),*
        }

        impl $crate::ops::contract::Uniform for $name {
            const TYPE: $crate::ops::contract::UniformType =
                $crate::ops::contract::UniformType::Struct(
                    <$name as $crate::ops::contract::UniformBlock>::LAYOUT,
                );
        }

        impl $crate::ops::contract::UniformBlock for $name {
            const LAYOUT: &'static $crate::ops::contract::UniformStruct =
                &$crate::ops::contract::UniformStruct {
                    name: stringify!($name),
                    size: ::core::mem::size_of::<$name>(),
                    members: &[$(
                        $crate::ops::contract::UniformMember {
                            name: stringify!($field),
                            offset: ::core::mem::offset_of!($name, $field),
                            ty: <$ty as $crate::ops::contract::Uniform>::TYPE,
                        }
                    ),*],
                };
        }
    };
}
pub(crate) use uniform_struct;

/// One WGSL entry point as the ops call it: shader file stem, entry name, the uniform block type
/// `P` and the access of storage bindings 1, 2, ... in order (binding 0 is always the uniform).
pub struct Kernel<P> {
    pub shader: &'static str,
    pub entry: &'static str,
    pub bindings: &'static [BindingKind],
    params: PhantomData<fn() -> P>,
}

// By hand: derived impls would ask `P` for the traits, which only the marker mentions.
impl<P> Clone for Kernel<P> {
    fn clone(&self) -> Self {
        *self
    }
}

impl<P> Copy for Kernel<P> {}

impl<P> std::fmt::Debug for Kernel<P> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}.wgsl::{}", self.shader, self.entry)
    }
}

impl<P: UniformBlock> Kernel<P> {
    pub const fn new(
        shader: &'static str,
        entry: &'static str,
        bindings: &'static [BindingKind],
    ) -> Self {
        Kernel {
            shader,
            entry,
            bindings,
            params: PhantomData,
        }
    }

    /// The declaration without its Rust type, for the contract test.
    pub const fn contract(&self) -> KernelContract {
        KernelContract {
            shader: self.shader,
            entry: self.entry,
            params: P::LAYOUT,
            bindings: self.bindings,
        }
    }

    /// A dispatch of this entry point with storage dtype `dtype` and uniform block `params`; the
    /// op adds one [`super::Bind`] per declared binding, in order.
    pub fn dispatch(&self, dtype: DType, params: &P) -> Dispatch {
        Dispatch {
            shader: self.shader,
            entry: self.entry,
            dtype,
            constants: Vec::new(),
            params: bytemuck::bytes_of(params).to_vec(),
            binding_kinds: self.bindings,
            bindings: Vec::new(),
            workgroups: [1, 1, 1],
            label: None,
        }
    }
}

/// A [`Kernel`] declaration as data: what `tests/contract.rs` compares with the WGSL.
#[derive(Debug, Clone, Copy)]
pub struct KernelContract {
    pub shader: &'static str,
    pub entry: &'static str,
    pub params: &'static UniformStruct,
    pub bindings: &'static [BindingKind],
}
