//! Picks moved onto the object they were meant to grasp ([`PickSnap`]).
//!
//! CLIPort's suction grasps what the cup touches, so a pick read a centimetre off a 2 cm letter
//! stroke grasps nothing, and the same video read again misses again. The object a
//! pick-and-place carries leaves its place, so the pixels around the pick that differ between
//! the first and the last frame show where it stood; a pick off them moves to the nearest one.

use bytemuck::Zeroable;

use super::contract::{uniform_struct, Kernel, KernelContract};
use super::{common_dtype, expect_inputs, frame_pair_dims, grid, Bind, Cost, KernelPlan, Op};
use crate::error::Result;
use crate::gpu::BindingKind::{ReadOnly, ReadWrite};
use crate::gpu::Gpu;
use crate::tensor::{DType, HostTensor, TensorDesc};

const SHADER: &str = "pick_snap";
/// Clips per workgroup (one invocation each).
const WG: u32 = 64;
/// Widest search window (pixels per side).
pub const MAX_SIDE: usize = 64;

uniform_struct! {
    struct Params {
        clips: u32,
        h: u32,
        w: u32,
        side: u32,
        radius: f32,
        threshold: f32,
        _pad0: f32,
        _pad1: f32,
    }
}

/// first, last, picks, snapped.
const SNAP: Kernel<Params> = Kernel::new(
    SHADER,
    "pick_snap",
    &[ReadOnly, ReadOnly, ReadOnly, ReadWrite],
);

pub const KERNELS: &[KernelContract] = &[SNAP.contract()];

/// Inputs: `first` and `last` images [B, 3, H, W] and `picks` [B, 2] (x, y in pixels, pixel (i,
/// j) centred at (i + 0.5, j + 0.5)). A pixel is *changed* where the sum over RGB of |first -
/// last| exceeds `threshold` (the images' units), *interior* where it and its four neighbours
/// are changed. Output f32 [B, 2]: the pick when its pixel is interior, else the centre of the
/// nearest interior pixel whose centre is within `radius`, else of the nearest changed one,
/// else the pick as given (the first in row-major order at equal distance). A suction cup on
/// an object's edge pixel grasps nothing.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PickSnap {
    pub radius: f32,
    pub threshold: f32,
}

impl PickSnap {
    /// The settings measured on held-out Pack Object clips, for images in [-1, 1] of side
    /// `size`: 8 px at 64 px, 60 levels of 255 summed over RGB.
    pub fn for_size(size: usize) -> PickSnap {
        PickSnap {
            radius: 8.0 * size as f32 / 64.0,
            threshold: 60.0 / 127.5,
        }
    }

    pub fn side(&self) -> usize {
        (2.0 * self.radius).floor() as usize + 2
    }

    fn dims(&self, inputs: &[TensorDesc]) -> Result<(usize, usize, usize)> {
        frame_pair_dims(
            self.name(),
            inputs,
            (2, "picks (x, y)"),
            (self.radius, self.side(), MAX_SIDE),
        )
    }

    /// The kernel's loop for one clip, in plain Rust.
    fn snap(
        &self,
        first: &[f32],
        last: &[f32],
        (h, w): (usize, usize),
        [u, v]: [f32; 2],
    ) -> [f32; 2] {
        let changed = |x: i64, y: i64| {
            if x < 0 || y < 0 || x >= w as i64 || y >= h as i64 {
                return false;
            }
            let at = |c: usize| (c * h + y as usize) * w + x as usize;
            let d: f32 = (0..3)
                .map(|c| (first[at(c)] - last[at(c)]).abs())
                .fold(0.0, |s, e| s + e);
            d > self.threshold
        };
        let interior = |x: i64, y: i64| {
            changed(x, y)
                && changed(x - 1, y)
                && changed(x + 1, y)
                && changed(x, y - 1)
                && changed(x, y + 1)
        };
        if interior(u.floor() as i64, v.floor() as i64) {
            return [u, v];
        }
        let (ox, oy) = (
            (u - self.radius).floor() as i64,
            (v - self.radius).floor() as i64,
        );
        let side = self.side();
        let r2 = self.radius * self.radius;
        let (mut inner, mut edge) = ((r2, None), (r2, None));
        for k in 0..side * side {
            let (i, j) = (ox + (k % side) as i64, oy + (k / side) as i64);
            let (cx, cy) = (i as f32 + 0.5, j as f32 + 0.5);
            let d = (cx - u) * (cx - u) + (cy - v) * (cy - v);
            if d < edge.0 && changed(i, j) {
                edge = (d, Some([cx, cy]));
            }
            if d < inner.0 && interior(i, j) {
                inner = (d, Some([cx, cy]));
            }
        }
        inner.1.or(edge.1).unwrap_or([u, v])
    }
}

impl Op for PickSnap {
    fn name(&self) -> &'static str {
        "pick_snap"
    }

    fn infer(&self, inputs: &[TensorDesc]) -> Result<Vec<TensorDesc>> {
        expect_inputs(self.name(), inputs, 3)?;
        common_dtype(self.name(), inputs)?;
        let (b, _, _) = self.dims(inputs)?;
        Ok(vec![TensorDesc::new([b, 2], DType::F32)])
    }

    fn plan(&self, gpu: &Gpu, inputs: &[TensorDesc], _: &[TensorDesc]) -> Result<KernelPlan> {
        let (b, h, w) = self.dims(inputs)?;
        let params = Params {
            clips: b as u32,
            h: h as u32,
            w: w as u32,
            side: self.side() as u32,
            radius: self.radius,
            threshold: self.threshold,
            ..Zeroable::zeroed()
        };
        Ok(KernelPlan::single(
            SNAP.dispatch(inputs[0].dtype, &params)
                .constant("WG", WG as f64)
                .workgroups(grid(gpu, b.div_ceil(WG as usize) as u64))
                .bind(Bind::input(0))
                .bind(Bind::input(1))
                .bind(Bind::input(2))
                .bind(Bind::output(0)),
        ))
    }

    fn cpu(&self, inputs: &[&HostTensor]) -> Result<Vec<HostTensor>> {
        let descs: Vec<TensorDesc> = inputs.iter().map(|x| x.desc(DType::F32)).collect();
        let (b, h, w) = self.dims(&descs)?;
        let image = 3 * h * w;
        let out = (0..b)
            .flat_map(|k| {
                let frame = k * image..(k + 1) * image;
                let pick = [inputs[2].data[2 * k], inputs[2].data[2 * k + 1]];
                self.snap(
                    &inputs[0].data[frame.clone()],
                    &inputs[1].data[frame],
                    (h, w),
                    pick,
                )
            })
            .collect();
        Ok(vec![HostTensor::new([b, 2], out)?])
    }

    fn cost(&self, inputs: &[TensorDesc], outputs: &[TensorDesc]) -> Cost {
        let cells = (self.side() * self.side()) as f64;
        Cost {
            flops: outputs[0].numel() as f64 * cells * 8.0,
            ..Cost::memory(inputs, outputs)
        }
    }
}
