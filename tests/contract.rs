//! The Rust-WGSL contract, checked without a GPU: every entry point of every shader file, in
//! every storage dtype, is reflected with naga and compared with the Rust declaration the ops
//! dispatch it with (`ardup_gpu::ops::kernels()`, declared next to each op with
//! `ops::contract::Kernel`):
//! - the uniform at @binding(0): its struct size, and each member's name, offset, size and scalar
//!   kind against the Rust `Params` type's fields (nested structs member by member);
//! - the storage bindings the entry point uses (naga's per-entry `GlobalUse`): each must be one
//!   the Rust side binds, with the same access (`var<storage, read>` for `ReadOnly`,
//!   `read_write` for `ReadWrite`); a binding the Rust side passes but the entry point leaves
//!   unused must still match a declaration of the module at that index (kernels of one family
//!   often share one layout);
//! - every WGSL entry point has exactly one Rust declaration, and every declaration an entry
//!   point, so a new kernel cannot skip the check.

use std::collections::{BTreeMap, BTreeSet};

use ardup_gpu::gpu::shaders::{self, SHADERS};
use ardup_gpu::gpu::BindingKind::{self, ReadOnly, ReadWrite};
use ardup_gpu::ops::contract::{KernelContract, ScalarKind, UniformStruct, UniformType};
use ardup_gpu::tensor::DType;

/// Every storage dtype `shaders::instantiate` produces: ops pick it from their tensors, so any
/// entry point may be compiled in any of them.
const DTYPES: [DType; 3] = [DType::F32, DType::F16, DType::U32];

struct Reflection {
    module: naga::Module,
    info: naga::valid::ModuleInfo,
    layouter: naga::proc::Layouter,
}

fn reflect(shader: &str, text: &str) -> Result<Reflection, String> {
    let module = naga::front::wgsl::parse_str(text).map_err(|e| e.emit_to_string(text))?;
    let info = naga::valid::Validator::new(
        naga::valid::ValidationFlags::all(),
        naga::valid::Capabilities::all(),
    )
    .validate(&module)
    .map_err(|e| format!("{shader}.wgsl does not validate: {e:?}"))?;
    let mut layouter = naga::proc::Layouter::default();
    layouter
        .update(module.to_ctx())
        .map_err(|e| format!("{shader}.wgsl layout: {e}"))?;
    Ok(Reflection {
        module,
        info,
        layouter,
    })
}

fn access_name(kind: BindingKind) -> &'static str {
    match kind {
        BindingKind::ReadOnly => "read-only",
        BindingKind::ReadWrite => "read-write",
    }
}

/// The binding kind a WGSL storage declaration needs from the pipeline layout.
fn storage_kind(access: naga::StorageAccess) -> BindingKind {
    if access.contains(naga::StorageAccess::STORE) {
        BindingKind::ReadWrite
    } else {
        BindingKind::ReadOnly
    }
}

fn scalar_name(kind: ScalarKind) -> &'static str {
    match kind {
        ScalarKind::U32 => "u32",
        ScalarKind::I32 => "i32",
        ScalarKind::F32 => "f32",
    }
}

/// The scalar a plain WGSL type is made of, as the Rust side names it; `None` for structs and
/// for scalars Rust uniform blocks do not carry (bool, f16, ...).
fn wgsl_scalar(module: &naga::Module, ty: naga::Handle<naga::Type>) -> Option<ScalarKind> {
    let scalar = match module.types[ty].inner {
        naga::TypeInner::Scalar(s) => s,
        naga::TypeInner::Vector { scalar, .. } | naga::TypeInner::Matrix { scalar, .. } => scalar,
        naga::TypeInner::Array { base, .. } => return wgsl_scalar(module, base),
        _ => return None,
    };
    match (scalar.kind, scalar.width) {
        (naga::ScalarKind::Uint, 4) => Some(ScalarKind::U32),
        (naga::ScalarKind::Sint, 4) => Some(ScalarKind::I32),
        (naga::ScalarKind::Float, 4) => Some(ScalarKind::F32),
        _ => None,
    }
}

fn type_name(module: &naga::Module, ty: naga::Handle<naga::Type>) -> String {
    use naga::common::wgsl::TypeContext;
    module.to_ctx().type_to_string(ty)
}

/// Compares the Rust layout `rust` with the WGSL struct type `ty`; `path` names it in messages
/// ("Params", "Params.q").
fn compare_struct(
    r: &Reflection,
    path: &str,
    rust: &UniformStruct,
    ty: naga::Handle<naga::Type>,
    errors: &mut Vec<String>,
) {
    let naga::TypeInner::Struct {
        ref members, span, ..
    } = r.module.types[ty].inner
    else {
        errors.push(format!(
            "{path}: Rust has struct {}, WGSL has {}",
            rust.name,
            type_name(&r.module, ty)
        ));
        return;
    };
    let wgsl_name = type_name(&r.module, ty);
    if rust.size != span as usize {
        errors.push(format!(
            "{path}: Rust {} is {} bytes, WGSL {wgsl_name} is {span}",
            rust.name, rust.size
        ));
    }
    let wgsl_member_name = |m: &naga::StructMember| m.name.clone().unwrap_or_default();
    for i in 0..rust.members.len().max(members.len()) {
        let (rm, wm) = match (rust.members.get(i), members.get(i)) {
            (Some(rm), Some(wm)) => (rm, wm),
            (Some(rm), None) => {
                errors.push(format!(
                    "{path} field {i}: Rust `{}` (offset {}), WGSL {wgsl_name} ends after {} members",
                    rm.name,
                    rm.offset,
                    members.len()
                ));
                return;
            }
            (None, Some(wm)) => {
                errors.push(format!(
                    "{path} field {i}: WGSL `{}` (offset {}), Rust {} ends after {} fields",
                    wgsl_member_name(wm),
                    wm.offset,
                    rust.name,
                    rust.members.len()
                ));
                return;
            }
            (None, None) => unreachable!("i is below one of the lengths"),
        };
        let name = wgsl_member_name(wm);
        let wgsl_size = r.layouter[wm.ty].size as usize;
        let rust_scalar = match rm.ty {
            UniformType::Plain { scalar, .. } => Some(scalar),
            UniformType::Struct(_) => None,
        };
        let wgsl_type = type_name(&r.module, wm.ty);
        let rust_type = match rm.ty {
            UniformType::Plain { scalar, size } => {
                format!("{} x {}", size / 4, scalar_name(scalar))
            }
            UniformType::Struct(s) => s.name.to_string(),
        };
        let scalar_differs = rust_scalar.is_some() && rust_scalar != wgsl_scalar(&r.module, wm.ty);
        let kind_differs = matches!(rm.ty, UniformType::Struct(_))
            != matches!(r.module.types[wm.ty].inner, naga::TypeInner::Struct { .. });
        let misaligned = rm.name != name || rm.offset != wm.offset as usize;
        if misaligned || rm.ty.size() != wgsl_size || scalar_differs || kind_differs {
            errors.push(format!(
                "{path} field {i}: Rust `{}` at offset {} ({} bytes, {rust_type}), WGSL `{name}` at offset {} ({wgsl_size} bytes, {wgsl_type})",
                rm.name, rm.offset, rm.ty.size(), wm.offset
            ));
        }
        if misaligned || kind_differs {
            // The fields after this one no longer pair up; their messages would only repeat it.
            return;
        }
        if let UniformType::Struct(nested) = rm.ty {
            compare_struct(r, &format!("{path}.{}", rm.name), nested, wm.ty, errors);
        }
    }
}

/// A global an entry point uses, by binding.
struct Used {
    name: String,
    space: naga::AddressSpace,
    ty: naga::Handle<naga::Type>,
}

/// Everything wrong with `kernel` against entry point `ep_index` of `r`, without the
/// shader/entry prefix.
fn compare_entry(r: &Reflection, ep_index: usize, kernel: &KernelContract) -> Vec<String> {
    let mut errors = Vec::new();
    let uses = r.info.get_entry_point(ep_index);
    let mut used: BTreeMap<u32, Vec<Used>> = BTreeMap::new();
    for (handle, global) in r.module.global_variables.iter() {
        if uses[handle].is_empty() {
            continue;
        }
        let name = global.name.clone().unwrap_or_default();
        match global.space {
            naga::AddressSpace::Uniform | naga::AddressSpace::Storage { .. } => {}
            naga::AddressSpace::Function
            | naga::AddressSpace::Private
            | naga::AddressSpace::WorkGroup => continue,
            other => {
                errors.push(format!(
                    "uses `{name}` in {other:?}, which the ops' bind groups cannot provide"
                ));
                continue;
            }
        }
        let Some(binding) = &global.binding else {
            errors.push(format!("uses `{name}`, which has no @binding"));
            continue;
        };
        if binding.group != 0 {
            errors.push(format!(
                "uses `{name}` at @group({}); the ops bind group 0 only",
                binding.group
            ));
            continue;
        }
        used.entry(binding.binding).or_default().push(Used {
            name,
            space: global.space,
            ty: global.ty,
        });
    }

    // Binding 0: the uniform block.
    match used.remove(&0).unwrap_or_default().as_slice() {
        [] => errors.push(format!(
            "uses no uniform at @binding(0); Rust declares {}",
            kernel.params.name
        )),
        [u] if u.space == naga::AddressSpace::Uniform => {
            compare_struct(r, kernel.params.name, kernel.params, u.ty, &mut errors);
        }
        [u] => errors.push(format!(
            "@binding(0) `{}` is {:?}; binding 0 is the uniform block",
            u.name, u.space
        )),
        several => errors.push(format!(
            "uses {} globals at @binding(0): {}",
            several.len(),
            several
                .iter()
                .map(|u| format!("`{}`", u.name))
                .collect::<Vec<_>>()
                .join(", ")
        )),
    }

    // Bindings 1..: storage, in the order the Rust side binds them.
    for (&binding, globals) in &used {
        for u in globals {
            let naga::AddressSpace::Storage { access } = u.space else {
                errors.push(format!(
                    "@binding({binding}) `{}` is {:?}; only binding 0 may be a uniform",
                    u.name, u.space
                ));
                continue;
            };
            let wgsl = storage_kind(access);
            match kernel.bindings.get(binding as usize - 1) {
                None => errors.push(format!(
                    "uses @binding({binding}) `{}` ({}), Rust binds {} storage buffers (bindings 1..={})",
                    u.name,
                    access_name(wgsl),
                    kernel.bindings.len(),
                    kernel.bindings.len()
                )),
                Some(&rust) if rust != wgsl => errors.push(format!(
                    "@binding({binding}) `{}`: Rust binds it {}, WGSL declares it {}",
                    u.name,
                    access_name(rust),
                    access_name(wgsl)
                )),
                Some(_) => {}
            }
        }
    }
    for (i, &rust) in kernel.bindings.iter().enumerate() {
        let binding = i as u32 + 1;
        if used.contains_key(&binding) {
            continue;
        }
        // Unused here: allowed as part of a layout the module's other entry points share, so
        // it must still agree with a declaration at that index.
        let declared: Vec<(String, BindingKind)> = r
            .module
            .global_variables
            .iter()
            .filter(|(_, g)| {
                g.binding
                    .as_ref()
                    .is_some_and(|b| b.group == 0 && b.binding == binding)
            })
            .filter_map(|(_, g)| match g.space {
                naga::AddressSpace::Storage { access } => {
                    Some((g.name.clone().unwrap_or_default(), storage_kind(access)))
                }
                _ => None,
            })
            .collect();
        if declared.is_empty() {
            errors.push(format!(
                "Rust binds @binding({binding}) ({}), the shader declares no storage there",
                access_name(rust)
            ));
        } else if !declared.iter().any(|(_, kind)| *kind == rust) {
            let names: Vec<String> = declared
                .iter()
                .map(|(n, k)| format!("`{n}` {}", access_name(*k)))
                .collect();
            errors.push(format!(
                "@binding({binding}), unused by this entry point: Rust binds it {}, the shader declares {}",
                access_name(rust),
                names.join(", ")
            ));
        }
    }
    errors
}

/// Contract violations of `kernels` (the declarations for shader file `shader`) against its
/// text in each dtype, and the entry points either side lacks. Each message is prefixed with
/// `shader.wgsl::entry` and lists the dtypes it holds for.
fn check_shader(
    shader: &str,
    text_for: impl Fn(DType) -> Result<String, String>,
    kernels: &[&KernelContract],
) -> Vec<String> {
    // Message -> (entry points, dtypes) it holds for, in the order first seen: a Params type
    // shared by several entry points gives one line, not one per entry and dtype.
    let mut found: Vec<(String, Vec<String>, Vec<&'static str>)> = Vec::new();
    let mut note = |message: String, entry: &str, dtype: Option<DType>| {
        let at = match found.iter().position(|(m, ..)| *m == message) {
            Some(at) => at,
            None => {
                found.push((message, Vec::new(), Vec::new()));
                found.len() - 1
            }
        };
        let (_, entries, dtypes) = &mut found[at];
        if !entry.is_empty() && !entries.iter().any(|e| e == entry) {
            entries.push(entry.to_string());
        }
        if let Some(d) = dtype.filter(|d| !dtypes.contains(&d.name())) {
            dtypes.push(d.name());
        }
    };
    let mut entries_seen = BTreeSet::new();
    for dtype in DTYPES {
        let reflection = text_for(dtype).and_then(|text| reflect(shader, &text));
        let r = match reflection {
            Ok(r) => r,
            Err(e) => {
                note(e, "", Some(dtype));
                continue;
            }
        };
        for (i, ep) in r.module.entry_points.iter().enumerate() {
            entries_seen.insert(ep.name.clone());
            let declared: Vec<_> = kernels.iter().filter(|k| k.entry == ep.name).collect();
            let messages = match declared.as_slice() {
                [] => vec![
                    "has no Rust declaration (a `Kernel` in its op's file, listed in its KERNELS)"
                        .to_string(),
                ],
                [kernel] => compare_entry(&r, i, kernel),
                several => vec![format!("has {} Rust declarations", several.len())],
            };
            for m in messages {
                note(m, &ep.name, Some(dtype));
            }
        }
    }
    for k in kernels {
        if !entries_seen.contains(k.entry) {
            note(
                "declared in Rust, but the shader has no such entry point".to_string(),
                k.entry,
                None,
            );
        }
    }
    found
        .into_iter()
        .map(|(message, entries, dtypes)| {
            let dtypes = if dtypes.is_empty() || dtypes.len() == DTYPES.len() {
                String::new()
            } else {
                format!(" [{}]", dtypes.join(", "))
            };
            if entries.is_empty() {
                format!("{shader}.wgsl: {message}{dtypes}")
            } else {
                format!("{shader}.wgsl::{}: {message}{dtypes}", entries.join(", "))
            }
        })
        .collect()
}

#[test]
fn every_wgsl_entry_point_matches_its_rust_declaration() {
    let kernels: Vec<&KernelContract> = ardup_gpu::ops::kernels().collect();
    let mut errors = Vec::new();
    for k in &kernels {
        if !SHADERS.iter().any(|(name, _)| *name == k.shader) {
            errors.push(format!(
                "{}.wgsl::{}: declared in Rust, but there is no shaders/{}.wgsl",
                k.shader, k.entry, k.shader
            ));
        }
    }
    let mut entry_points = 0;
    for (shader, _) in SHADERS {
        let declared: Vec<&KernelContract> = kernels
            .iter()
            .copied()
            .filter(|k| k.shader == *shader)
            .collect();
        entry_points += declared.len();
        errors.extend(check_shader(
            shader,
            |dtype| shaders::instantiate(shader, dtype).map_err(|e| e.to_string()),
            &declared,
        ));
    }
    assert!(
        errors.is_empty(),
        "{} Rust-WGSL contract violations:\n{}",
        errors.len(),
        errors.join("\n")
    );
    assert!(entry_points > 0, "no kernels declared");
}

// The checker itself, on a small shader and hand-written declarations: drift of each kind is
// reported, naming the entry point, the field or binding and both sides.

const PROBE: &str = "
struct Inner { a: u32, b: f32 }
struct Params { n: u32, scale: f32, _pad0: u32, _pad1: u32, inner: Inner, shape: array<vec4<u32>, 2> }
@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> x: array<elem>;
@group(0) @binding(2) var<storage, read_write> y: array<elem>;
@group(0) @binding(3) var<storage, read_write> spare: array<u32>;

@compute @workgroup_size(64)
fn copy(@builtin(global_invocation_id) id: vec3<u32>) {
    if (id.x < p.n + p.inner.a + p.shape[0].x) { y[id.x] = x[id.x] * elem(p.scale + p.inner.b); }
}

@compute @workgroup_size(64)
fn fill(@builtin(global_invocation_id) id: vec3<u32>) {
    if (id.x < p.n) { spare[id.x] = 0u; }
}
";

const fn plain(scalar: ScalarKind, size: usize) -> UniformType {
    UniformType::Plain { scalar, size }
}

static INNER: UniformStruct = UniformStruct {
    name: "Inner",
    size: 8,
    members: &[
        ardup_gpu::ops::contract::UniformMember {
            name: "a",
            offset: 0,
            ty: plain(ScalarKind::U32, 4),
        },
        ardup_gpu::ops::contract::UniformMember {
            name: "b",
            offset: 4,
            ty: plain(ScalarKind::F32, 4),
        },
    ],
};

fn probe_params(members: &'static [ardup_gpu::ops::contract::UniformMember]) -> UniformStruct {
    UniformStruct {
        name: "Params",
        size: members
            .last()
            .map_or(0, |m| m.offset + m.ty.size())
            .div_ceil(16)
            * 16,
        members,
    }
}

fn member(
    name: &'static str,
    offset: usize,
    ty: UniformType,
) -> ardup_gpu::ops::contract::UniformMember {
    ardup_gpu::ops::contract::UniformMember { name, offset, ty }
}

fn probe_check(
    params: UniformStruct,
    copy: &'static [BindingKind],
    fill: &'static [BindingKind],
) -> Vec<String> {
    let params: &'static UniformStruct = Box::leak(Box::new(params));
    let kernels = [
        KernelContract {
            shader: "probe",
            entry: "copy",
            params,
            bindings: copy,
        },
        KernelContract {
            shader: "probe",
            entry: "fill",
            params,
            bindings: fill,
        },
    ];
    let refs: Vec<&KernelContract> = kernels.iter().collect();
    check_shader(
        "probe",
        |dtype| shaders::instantiate_source("probe", PROBE, dtype).map_err(|e| e.to_string()),
        &refs,
    )
}

fn good_members() -> Vec<ardup_gpu::ops::contract::UniformMember> {
    vec![
        member("n", 0, plain(ScalarKind::U32, 4)),
        member("scale", 4, plain(ScalarKind::F32, 4)),
        member("_pad0", 8, plain(ScalarKind::U32, 4)),
        member("_pad1", 12, plain(ScalarKind::U32, 4)),
        member("inner", 16, UniformType::Struct(&INNER)),
        member("shape", 32, plain(ScalarKind::U32, 32)),
    ]
}

#[test]
fn checker_accepts_a_matching_declaration() {
    let members = good_members().leak();
    let errors = probe_check(
        probe_params(members),
        &[ReadOnly, ReadWrite],
        &[ReadOnly, ReadWrite, ReadWrite],
    );
    assert!(errors.is_empty(), "{errors:#?}");
}

/// The probe's messages with `change` applied to a matching Rust layout.
fn probe_drift(change: impl FnOnce(&mut Vec<ardup_gpu::ops::contract::UniformMember>)) -> String {
    let mut members = good_members();
    change(&mut members);
    probe_check(
        probe_params(members.leak()),
        &[ReadOnly, ReadWrite],
        &[ReadOnly, ReadWrite, ReadWrite],
    )
    .join("\n")
}

#[test]
fn checker_reports_reordered_retyped_and_added_fields() {
    let swapped = probe_drift(|m| {
        m[0] = member("scale", 0, plain(ScalarKind::F32, 4));
        m[1] = member("n", 4, plain(ScalarKind::U32, 4));
    });
    let want =
        "probe.wgsl::copy, fill: Params field 0: Rust `scale` at offset 0 (4 bytes, 1 x f32), \
                WGSL `n` at offset 0 (4 bytes, u32)";
    assert!(swapped.contains(want), "missing {want:?} in:\n{swapped}");

    static INNER_U32: UniformStruct = UniformStruct {
        name: "Inner",
        size: 8,
        members: &[
            ardup_gpu::ops::contract::UniformMember {
                name: "a",
                offset: 0,
                ty: plain(ScalarKind::U32, 4),
            },
            ardup_gpu::ops::contract::UniformMember {
                name: "b",
                offset: 4,
                ty: plain(ScalarKind::U32, 4),
            },
        ],
    };
    let retyped = probe_drift(|m| m[4] = member("inner", 16, UniformType::Struct(&INNER_U32)));
    let want =
        "probe.wgsl::copy, fill: Params.inner field 1: Rust `b` at offset 4 (4 bytes, 1 x u32), \
                WGSL `b` at offset 4 (4 bytes, f32)";
    assert!(retyped.contains(want), "missing {want:?} in:\n{retyped}");

    let added = probe_drift(|m| m.push(member("extra", 64, plain(ScalarKind::U32, 4))));
    for want in [
        "probe.wgsl::copy, fill: Params: Rust Params is 80 bytes, WGSL Params is 64",
        "probe.wgsl::copy, fill: Params field 6: Rust `extra` (offset 64), WGSL Params ends after 6 members",
    ] {
        assert!(added.contains(want), "missing {want:?} in:\n{added}");
    }
}

#[test]
fn checker_reports_binding_access_count_and_coverage() {
    let members = good_members().leak();
    let errors = probe_check(
        probe_params(members),
        // y flipped to read-only; one binding too many.
        &[ReadOnly, ReadOnly, ReadWrite, ReadOnly],
        // spare missing.
        &[ReadOnly, ReadWrite],
    )
    .join("\n");
    for want in [
        "probe.wgsl::copy: @binding(2) `y`: Rust binds it read-only, WGSL declares it read-write",
        "probe.wgsl::copy: Rust binds @binding(4) (read-only), the shader declares no storage there",
        "probe.wgsl::fill: uses @binding(3) `spare` (read-write), Rust binds 2 storage buffers",
    ] {
        assert!(errors.contains(want), "missing {want:?} in:\n{errors}");
    }

    // An entry point without a declaration, and a declaration without an entry point.
    let params: &'static UniformStruct = Box::leak(Box::new(probe_params(members)));
    let stray = KernelContract {
        shader: "probe",
        entry: "gone",
        params,
        bindings: &[],
    };
    let copy = KernelContract {
        shader: "probe",
        entry: "copy",
        params,
        bindings: &[ReadOnly, ReadWrite],
    };
    let errors = check_shader(
        "probe",
        |dtype| shaders::instantiate_source("probe", PROBE, dtype).map_err(|e| e.to_string()),
        &[&copy, &stray],
    )
    .join("\n");
    for want in [
        "probe.wgsl::fill: has no Rust declaration",
        "probe.wgsl::gone: declared in Rust, but the shader has no such entry point",
    ] {
        assert!(errors.contains(want), "missing {want:?} in:\n{errors}");
    }
}
