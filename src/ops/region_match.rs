//! Region-level matching of x0's colour regions into later frames ([`RegionMatch`]): a cost
//! volume of colour-consistent pixel counts per region, frame and displacement.
//!
//! On small clips the manipulated objects are a few pixels wide and flat-coloured, so a patch
//! around a point sees only its own colour (or the table) and cannot tell where it went. Matching
//! the whole region (its x0 pixels laid out in its own shape) over the full plausible
//! displacement range finds long moves in one pass, and the count at zero displacement is plain
//! frame differencing against x0. A displaced match only counts where the frame changed from x0,
//! so an identical twin standing still elsewhere never passes for the region having moved.

use bytemuck::Zeroable;

use super::contract::{uniform_struct, Kernel, KernelContract};
use super::{common_dtype, expect_inputs, grid, Bind, Cost, KernelPlan, Op};
use crate::error::{Error, Result};
use crate::gpu::BindingKind::{ReadOnly, ReadWrite};
use crate::gpu::{AdapterClass, BindingKind, Gpu};
use crate::tensor::{DType, HostTensor, TensorDesc};

const SHADER: &str = "region_match";
/// Columns of the region table: half-open bounding box x0, y0, x1, y1, then four the kernel does
/// not read (the caller keeps the region's mean colour there for its own use).
pub const TABLE_COLS: usize = 8;
/// Largest search radius (in steps): the kernel's tie-break keys stay exact far beyond it.
pub const MAX_RADIUS: usize = 255;

uniform_struct! {
    struct Params {
        frames: u32,
        regions: u32,
        h: u32,
        w: u32,
        radius: u32,
        side: u32,
        step: u32,
        _pad0: u32,
        thresh: f32,
        still_fraction: f32,
        _pad1: f32,
        _pad2: f32,
    }
}

/// One layout for the three passes: frames, labels, region table, the result, then the two
/// scratch buffers (stillness per region and frame, best per row of displacements). Each pass
/// uses only some of them.
const PASS_BINDINGS: &[BindingKind] = &[
    ReadOnly, ReadOnly, ReadOnly, ReadWrite, ReadWrite, ReadWrite,
];
const STILL: Kernel<Params> = Kernel::new(SHADER, "region_still", PASS_BINDINGS);
const ROWS: Kernel<Params> = Kernel::new(SHADER, "region_rows", PASS_BINDINGS);
const BEST: Kernel<Params> = Kernel::new(SHADER, "region_best", PASS_BINDINGS);

pub const KERNELS: &[KernelContract] = &[STILL.contract(), ROWS.contract(), BEST.contract()];

/// Inputs: frames [T, 3, H, W] in [0, 1]; labels [H, W] (0 = no region, k + 1 = region k);
/// region table [K, 8] (see [`TABLE_COLS`]). Output: f32 [T, K, 3] per frame and region: the
/// in-place count, the best count and the best displacement index over the D = side^2
/// displacements (side = 2 * radius + 1; index iy * side + ix for d = step * (ix - radius,
/// iy - radius)). Best means most matched pixels, then the smaller |d|, then the lower index.
///
/// A region is *still* in a frame when at least `still_fraction` of its sampled pixels match at
/// zero displacement. Regions still in frame f or in the last frame are not searched in frame f:
/// their best is zero displacement (the caller reads them as not moved).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RegionMatch {
    /// Displacement search radius, in steps.
    pub radius: usize,
    /// Lattice step of both the displacements and the sampled region pixels.
    pub step: usize,
    /// Per-channel colour distance (same units as the frames) that still counts as a match.
    pub thresh: f32,
    /// Fraction of sampled pixels matching in place for a region to count as still.
    pub still_fraction: f32,
}

impl RegionMatch {
    /// Defaults for a clip of this size: a step that keeps about 64 lattice points on the longer
    /// side, and a radius covering 5/8 of it (objects move up to about half the image, plus their
    /// own extent).
    pub fn for_size(h: usize, w: usize) -> RegionMatch {
        let long = h.max(w).max(1);
        let step = long.div_ceil(64).max(1);
        RegionMatch {
            radius: (long * 5 / 8).div_ceil(step),
            step,
            thresh: 6.0 / 255.0,
            // The arm's cup covers part of a grasped object, and a placed object may be
            // rotated: half the region's pixels matching means it is seen.
            still_fraction: 0.5,
        }
    }

    pub fn side(&self) -> usize {
        2 * self.radius + 1
    }

    /// Level-0 displacement of displacement index `di`.
    pub fn displacement(&self, di: usize) -> [i64; 2] {
        let (s, r) = (self.step as i64, self.radius as i64);
        let side = self.side();
        [((di % side) as i64 - r) * s, ((di / side) as i64 - r) * s]
    }
}

fn dims(op: &RegionMatch, inputs: &[TensorDesc]) -> Result<(usize, usize, usize, usize)> {
    let name = op.name();
    let f = &inputs[0];
    if f.rank() != 4 || f.shape[1] != 3 {
        return Err(Error::shape(
            name,
            format!("expects frames [T, 3, H, W], found {:?}", f.shape),
        ));
    }
    let (t, h, w) = (f.shape[0], f.shape[2], f.shape[3]);
    if inputs[1].shape != [h, w] {
        return Err(Error::shape(
            name,
            format!("expects labels [{h}, {w}], found {:?}", inputs[1].shape),
        ));
    }
    let tb = &inputs[2];
    if tb.rank() != 2 || tb.shape[1] != TABLE_COLS {
        return Err(Error::shape(
            name,
            format!(
                "expects a region table [K, {TABLE_COLS}], found {:?}",
                tb.shape
            ),
        ));
    }
    if op.step == 0 {
        return Err(Error::shape(name, "expects step >= 1, found 0"));
    }
    Ok((t, tb.shape[0], h, w))
}

impl Op for RegionMatch {
    fn name(&self) -> &'static str {
        "region_match"
    }

    fn infer(&self, inputs: &[TensorDesc]) -> Result<Vec<TensorDesc>> {
        expect_inputs(self.name(), inputs, 3)?;
        let dtype = common_dtype(self.name(), inputs)?;
        let (t, k, _, _) = dims(self, inputs)?;
        let _ = dtype;
        if self.radius > MAX_RADIUS {
            return Err(Error::shape(
                self.name(),
                format!("expects radius <= {MAX_RADIUS}, found {}", self.radius),
            ));
        }
        Ok(vec![TensorDesc::new([t, k, 3], DType::F32)])
    }

    fn plan(&self, gpu: &Gpu, inputs: &[TensorDesc], _: &[TensorDesc]) -> Result<KernelPlan> {
        let (t, k, h, w) = dims(self, inputs)?;
        let params = Params {
            frames: t as u32,
            regions: k as u32,
            h: h as u32,
            w: w as u32,
            radius: self.radius as u32,
            side: self.side() as u32,
            step: self.step as u32,
            thresh: self.thresh,
            still_fraction: self.still_fraction,
            ..Zeroable::zeroed()
        };
        // One invocation per (frame, displacement), each looping over all regions, so every loop
        // has about the same length; lavapipe maps a workgroup to one thread's SIMD lanes, so a
        // small group spreads the volume over all cores.
        let wg: u32 = match gpu.class {
            AdapterClass::Lavapipe => 32,
            _ => 128,
        };
        let dispatch = |kernel: Kernel<Params>, n: usize| {
            kernel
                .dispatch(inputs[0].dtype, &params)
                .constant("WG", wg as f64)
                .bind(Bind::input(0))
                .bind(Bind::input(1))
                .bind(Bind::input(2))
                .bind(Bind::output(0))
                .bind(Bind::scratch(0))
                .bind(Bind::scratch(1))
                .workgroups(grid(gpu, n.max(1).div_ceil(wg as usize) as u64))
                .label(kernel.entry)
        };
        Ok(KernelPlan {
            scratch: vec![
                (8 * t * k).max(4) as u64,
                (8 * t * k * self.side()).max(4) as u64,
            ],
            dispatches: vec![
                dispatch(STILL, t * k),
                dispatch(ROWS, t * k * self.side()),
                dispatch(BEST, t * k),
            ],
            ..KernelPlan::default()
        })
    }

    fn cpu(&self, inputs: &[&HostTensor]) -> Result<Vec<HostTensor>> {
        let descs: Vec<TensorDesc> = inputs
            .iter()
            .map(|x| x.desc(crate::tensor::DType::F32))
            .collect();
        let (t, k, h, w) = dims(self, &descs)?;
        let d = self.side() * self.side();
        let zero = self.radius * self.side() + self.radius;
        let row = |r: usize| &inputs[2].data[r * TABLE_COLS..(r + 1) * TABLE_COLS];
        let count = |r: usize, f: usize, di: usize| {
            self.count(inputs[0], inputs[1], (r, row(r)), f, (h, w), di)
        };
        let still = |r: usize, f: usize| {
            let n = self.sampled(inputs[1], (r, row(r)), (h, w));
            n > 0 && count(r, f, zero) as f32 >= self.still_fraction * n as f32
        };
        let mut out = vec![0.0f32; t * k * d];
        for r in 0..k {
            let still_at_end = t > 0 && still(r, t - 1);
            for f in 0..t {
                let o = (f * k + r) * d;
                out[o + zero] = count(r, f, zero) as f32;
                if still_at_end || still(r, f) {
                    continue;
                }
                for di in (0..d).filter(|&di| di != zero) {
                    out[o + di] = count(r, f, di) as f32;
                }
            }
        }
        Ok(vec![HostTensor {
            shape: vec![t, k, 3],
            data: self.best_of(&out, t * k),
        }])
    }

    fn cost(&self, inputs: &[TensorDesc], outputs: &[TensorDesc]) -> Cost {
        // Every (frame, region, displacement) visits its region's sampled box at worst; assume
        // boxes average 1/16 of the image.
        let (h, w) = (inputs[1].shape[0], inputs[1].shape[1]);
        let sampled = (h * w) as f64 / (self.step * self.step) as f64 / 16.0;
        let volume = (outputs[0].numel() / 3 * self.side() * self.side()) as f64;
        Cost {
            flops: volume * sampled * 8.0,
            ..Cost::memory(inputs, outputs)
        }
    }
}

impl RegionMatch {
    /// The kernel's reduction of a cost volume [T * K rows, D]: in-place count, best count, best
    /// index per row, scanning zero first and taking only strictly better displacements.
    fn best_of(&self, volume: &[f32], rows: usize) -> Vec<f32> {
        let d = self.side() * self.side();
        let zero = self.radius * self.side() + self.radius;
        let dist2 = |di: usize| {
            let [x, y] = self.displacement(di);
            (x * x + y * y) / (self.step * self.step) as i64
        };
        let mut out = Vec::with_capacity(3 * rows);
        for row in volume.chunks_exact(d).take(rows) {
            let mut best = zero;
            for di in (0..d).filter(|&di| di != zero) {
                let (n, b) = (row[di], row[best]);
                let wins = n > b || (n == b && (dist2(di), di) < (dist2(best), best));
                if wins {
                    best = di;
                }
            }
            out.extend([row[zero], row[best], best as f32]);
        }
        out
    }

    /// Sampled pixels of region k (lattice points of its box carrying its label).
    fn sampled(
        &self,
        labels: &HostTensor,
        (k, row): (usize, &[f32]),
        (h, w): (usize, usize),
    ) -> usize {
        let want = (k + 1) as f32;
        let bx = |v: f32, hi: usize| (v.max(0.0) as usize).min(hi);
        let (x0, y0, x1, y1) = (bx(row[0], w), bx(row[1], h), bx(row[2], w), bx(row[3], h));
        (y0..y1)
            .step_by(self.step)
            .flat_map(|y| (x0..x1).step_by(self.step).map(move |x| y * w + x))
            .filter(|&i| labels.data[i] == want)
            .count()
    }

    /// One cost-volume entry, the kernel's loop in plain Rust.
    fn count(
        &self,
        frames: &HostTensor,
        labels: &HostTensor,
        (k, row): (usize, &[f32]),
        f: usize,
        (h, w): (usize, usize),
        di: usize,
    ) -> usize {
        let want = (k + 1) as f32;
        let [dx, dy] = self.displacement(di);
        let bx = |v: f32, hi: usize| (v.max(0.0) as usize).min(hi);
        let (x0, y0, x1, y1) = (bx(row[0], w), bx(row[1], h), bx(row[2], w), bx(row[3], h));
        let hw = h * w;
        let mut n = 0;
        for y in (y0..y1).step_by(self.step) {
            for x in (x0..x1).step_by(self.step) {
                if labels.data[y * w + x] != want {
                    continue;
                }
                let (tx, ty) = (x as i64 + dx, y as i64 + dy);
                if tx < 0 || ty < 0 || tx >= w as i64 || ty >= h as i64 {
                    continue;
                }
                let (src, dst) = (y * w + x, ty as usize * w + tx as usize);
                let px =
                    |f: usize, i: usize| [0, 1, 2].map(|c| frames.data[f * 3 * hw + c * hw + i]);
                let near =
                    |a: [f32; 3], b: [f32; 3]| (0..3).all(|c| (a[c] - b[c]).abs() <= self.thresh);
                let v = px(f, dst);
                let moved = dx != 0 || dy != 0;
                let close = near(v, px(0, src)) && (!moved || !near(v, px(0, dst)));
                n += close as usize;
            }
        }
        n
    }
}
