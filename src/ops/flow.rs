//! Point tracking for flat-coloured scenes: an image pyramid ([`Pyramid`]) and coarse-to-fine
//! patch matching of every query point from frame 0 into each later frame ([`PatchTrack`]).
//!
//! Plain Lucas-Kanade needs gradients inside the patch; the interiors of flat-coloured objects
//! have none. Matching a small (3x3) colour patch over a wide search window finds where the
//! object's colour went; a distance prior breaks ties inside flat regions towards the smallest
//! motion, and the pyramid keeps the window affordable on large frames. Each frame
//! is matched against frame 0's patch (no drift), starting from the last visible position, and
//! a forward-backward check plus a matching-cost bound decide visibility.

use bytemuck::Zeroable;

use super::contract::{uniform_struct, Kernel, KernelContract};
use super::{common_dtype, expect_inputs, grid, Bind, Cost, KernelPlan, Op};
use crate::error::{Error, Result};
use crate::gpu::BindingKind::{ReadOnly, ReadWrite};
use crate::gpu::{AdapterClass, Gpu};
use crate::tensor::{DType, HostTensor, TensorDesc};

const SHADER: &str = "flow";
/// Most pyramid levels the kernel's parameter block holds.
pub const MAX_LEVELS: usize = 8;
const PR: i32 = 1;
const TRUNC: f32 = 0.09;
/// Summed squared patch difference under which a patch counts as unchanged (below one 8-bit
/// step on one value): such a point keeps its whole-pixel prediction without a search.
const STILL_COST: f32 = 4e-6;
const MAX_C: usize = 3;

/// Level sizes of a pyramid over [planes, h, w]: (offset, w, h) per level, and the total length.
pub fn pyramid_layout(
    planes: usize,
    h: usize,
    w: usize,
    levels: usize,
) -> (Vec<[usize; 3]>, usize) {
    let mut out = Vec::with_capacity(levels);
    let (mut off, mut lw, mut lh) = (0, w, h);
    for _ in 0..levels {
        out.push([off, lw, lh]);
        off += planes * lw * lh;
        lw = lw.div_ceil(2);
        lh = lh.div_ceil(2);
    }
    (out, off)
}

/// Levels so that the coarsest is about 64 px on its short side: small objects (a few pixels at
/// 64 x 64) keep their own colour in a 3x3 patch there instead of being averaged into the table.
pub fn default_levels(h: usize, w: usize) -> usize {
    let short = h.min(w).max(1) as f64;
    let l = 1 + (short / 64.0).log2().round().max(0.0) as usize;
    l.clamp(1, 5)
}

uniform_struct! {
    struct PyrParams {
        planes: u32,
        src_off: u32,
        dst_off: u32,
        sw: u32,
        sh: u32,
        dw: u32,
        dh: u32,
        _pad: u32,
    }
}

/// Frames in, pyramid out (level 0).
const PYR_COPY: Kernel<PyrParams> = Kernel::new(SHADER, "pyr_copy", &[ReadOnly, ReadWrite]);
/// The pyramid, read at one level and written at the next.
const PYR_DOWN: Kernel<PyrParams> = Kernel::new(SHADER, "pyr_down", &[ReadWrite]);
/// Pyramid, points, tracks, visibility.
const TRACK: Kernel<TrackParams> =
    Kernel::new(SHADER, "track", &[ReadOnly, ReadOnly, ReadWrite, ReadWrite]);

pub const KERNELS: &[KernelContract] =
    &[PYR_COPY.contract(), PYR_DOWN.contract(), TRACK.contract()];

/// [T, C, H, W] frames to a flat pyramid of `levels` levels (see [`pyramid_layout`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Pyramid {
    pub levels: usize,
}

fn frame_dims(op: &str, d: &TensorDesc) -> Result<(usize, usize, usize, usize)> {
    if d.rank() != 4 {
        return Err(Error::shape(
            op,
            format!("expects frames [T, C, H, W], found {:?}", d.shape),
        ));
    }
    Ok((d.shape[0], d.shape[1], d.shape[2], d.shape[3]))
}

fn check_levels(op: &str, levels: usize) -> Result<()> {
    if levels == 0 || levels > MAX_LEVELS {
        return Err(Error::shape(
            op,
            format!("levels must be 1..={MAX_LEVELS}, found {levels}"),
        ));
    }
    Ok(())
}

impl Op for Pyramid {
    fn name(&self) -> &'static str {
        "pyramid"
    }

    fn infer(&self, inputs: &[TensorDesc]) -> Result<Vec<TensorDesc>> {
        expect_inputs(self.name(), inputs, 1)?;
        check_levels(self.name(), self.levels)?;
        let (t, c, h, w) = frame_dims(self.name(), &inputs[0])?;
        let (_, total) = pyramid_layout(t * c, h, w, self.levels);
        Ok(vec![TensorDesc::new([total], inputs[0].dtype)])
    }

    fn plan(&self, gpu: &Gpu, inputs: &[TensorDesc], _: &[TensorDesc]) -> Result<KernelPlan> {
        let (t, c, h, w) = frame_dims(self.name(), &inputs[0])?;
        let planes = t * c;
        let (layout, _) = pyramid_layout(planes, h, w, self.levels);
        let wg = 256u32;
        let dtype = inputs[0].dtype;
        let mut plan = KernelPlan::default();
        let copy = PyrParams {
            planes: planes as u32,
            sw: w as u32,
            sh: h as u32,
            ..Zeroable::zeroed()
        };
        plan.dispatches.push(
            PYR_COPY
                .dispatch(dtype, &copy)
                .constant("WG", wg as f64)
                .bind(Bind::input(0))
                .bind(Bind::output(0))
                .workgroups(grid(gpu, (planes * h * w).div_ceil(wg as usize) as u64))
                .label("copy"),
        );
        for pair in layout.windows(2) {
            let ([so, sw, sh], [doff, dw, dh]) = (pair[0], pair[1]);
            let p = PyrParams {
                planes: planes as u32,
                src_off: so as u32,
                dst_off: doff as u32,
                sw: sw as u32,
                sh: sh as u32,
                dw: dw as u32,
                dh: dh as u32,
                _pad: 0,
            };
            plan.dispatches.push(
                PYR_DOWN
                    .dispatch(dtype, &p)
                    .constant("WG", wg as f64)
                    .bind(Bind::output(0))
                    .workgroups(grid(gpu, (planes * dw * dh).div_ceil(wg as usize) as u64))
                    .label("down"),
            );
        }
        Ok(plan)
    }

    fn cpu(&self, inputs: &[&HostTensor]) -> Result<Vec<HostTensor>> {
        let x = inputs[0];
        let (t, c, h, w) = frame_dims(self.name(), &x.desc(DType::F32))?;
        Ok(vec![HostTensor {
            shape: vec![pyramid_layout(t * c, h, w, self.levels).1],
            data: build_pyramid(&x.data, t * c, h, w, self.levels),
        }])
    }

    fn cost(&self, inputs: &[TensorDesc], outputs: &[TensorDesc]) -> Cost {
        Cost {
            flops: outputs[0].numel() as f64,
            ..Cost::memory(inputs, outputs)
        }
    }
}

/// The CPU pyramid: level 0 is the input, each next level averages in-bounds 2x2 blocks.
pub fn build_pyramid(x: &[f32], planes: usize, h: usize, w: usize, levels: usize) -> Vec<f32> {
    let (layout, total) = pyramid_layout(planes, h, w, levels);
    let mut out = vec![0.0f32; total];
    out[..x.len()].copy_from_slice(x);
    for pair in layout.windows(2) {
        let ([so, sw, sh], [doff, dw, dh]) = (pair[0], pair[1]);
        for p in 0..planes {
            for y in 0..dh {
                for xx in 0..dw {
                    let (mut acc, mut n) = (0.0f32, 0.0f32);
                    for (dy, dx) in [(0, 0), (0, 1), (1, 0), (1, 1)] {
                        let (sx, sy) = (2 * xx + dx, 2 * y + dy);
                        if sx < sw && sy < sh {
                            acc += out[so + p * sw * sh + sy * sw + sx];
                            n += 1.0;
                        }
                    }
                    out[doff + p * dw * dh + y * dw + xx] = acc / n.max(1.0);
                }
            }
        }
    }
    out
}

uniform_struct! {
    struct TrackParams {
        n: u32,
        frames: u32,
        channels: u32,
        levels: u32,
        radius: u32,
        _pad0: u32,
        fb_thresh: f32,
        cost_thresh: f32,
        prior: f32,
        _pad1: f32,
        _pad2: f32,
        _pad3: f32,
        level_off: [u32; 8],
        level_w: [u32; 8],
        level_h: [u32; 8],
    }
}

/// Tracks query points through a clip. Inputs: the flat pyramid of [`Pyramid`] over frames
/// [frames, channels, h, w], and points [N, 2] as (x, y) in frame 0 pixel-index coordinates.
/// Outputs: tracks [N, frames, 2] and visibility [N, frames] (1 visible, 0 not; frame 0 is 1).
/// A point with negative x is padding: its track repeats it, not visible after frame 0.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PatchTrack {
    pub frames: usize,
    pub channels: usize,
    pub h: usize,
    pub w: usize,
    pub levels: usize,
    /// Search radius at the coarsest level, in that level's pixels.
    pub radius: usize,
    /// Refinement radius at each finer level.
    pub refine: usize,
    /// Forward-backward error bound in level-0 pixels.
    pub fb_thresh: f32,
    /// Bound on the mean truncated squared difference per patch value.
    pub cost_thresh: f32,
    /// Penalty per squared pixel away from the prediction.
    pub prior: f32,
}

impl PatchTrack {
    /// Defaults for a clip of this shape: levels from the size, radius 16 at the coarsest level,
    /// a forward-backward bound of 1.5 px per 64 px of image.
    pub fn new(frames: usize, channels: usize, h: usize, w: usize) -> PatchTrack {
        PatchTrack {
            frames,
            channels,
            h,
            w,
            levels: default_levels(h, w),
            radius: 16,
            refine: 2,
            fb_thresh: 1.5 * (h.max(w) as f32 / 64.0).max(1.0),
            cost_thresh: 0.02,
            prior: 2e-3,
        }
    }

    fn layout(&self) -> (Vec<[usize; 3]>, usize) {
        pyramid_layout(self.frames * self.channels, self.h, self.w, self.levels)
    }
}

impl Op for PatchTrack {
    fn name(&self) -> &'static str {
        "patch_track"
    }

    fn infer(&self, inputs: &[TensorDesc]) -> Result<Vec<TensorDesc>> {
        expect_inputs(self.name(), inputs, 2)?;
        let dtype = common_dtype(self.name(), inputs)?;
        check_levels(self.name(), self.levels)?;
        if self.channels == 0 || self.channels > MAX_C || self.frames == 0 {
            return Err(Error::shape(
                self.name(),
                format!(
                    "expects 1..={MAX_C} channels and at least 1 frame, found {} channels, {} frames",
                    self.channels, self.frames
                ),
            ));
        }
        let total = self.layout().1;
        if inputs[0].shape != [total] {
            return Err(Error::shape(
                self.name(),
                format!(
                    "expects a pyramid [{total}] of [{}, {}, {}, {}] frames, found {:?}",
                    self.frames, self.channels, self.h, self.w, inputs[0].shape
                ),
            ));
        }
        let p = &inputs[1];
        if p.rank() != 2 || p.shape[1] != 2 {
            return Err(Error::shape(
                self.name(),
                format!("expects points [N, 2], found {:?}", p.shape),
            ));
        }
        let n = p.shape[0];
        Ok(vec![
            TensorDesc::new([n, self.frames, 2], dtype),
            TensorDesc::new([n, self.frames], dtype),
        ])
    }

    fn plan(&self, gpu: &Gpu, inputs: &[TensorDesc], _: &[TensorDesc]) -> Result<KernelPlan> {
        let n = inputs[1].shape[0];
        let (layout, _) = self.layout();
        let mut params = TrackParams {
            n: n as u32,
            frames: self.frames as u32,
            channels: self.channels as u32,
            levels: self.levels as u32,
            radius: self.radius as u32,
            fb_thresh: self.fb_thresh,
            cost_thresh: self.cost_thresh,
            prior: self.prior,
            ..Zeroable::zeroed()
        };
        for (l, [o, w, h]) in layout.iter().enumerate() {
            params.level_off[l] = *o as u32;
            params.level_w[l] = *w as u32;
            params.level_h[l] = *h as u32;
        }
        // One point per invocation with a long serial loop: small workgroups keep lavapipe's
        // threads busy with few points; discrete GPUs want full warps.
        let wg: u32 = match gpu.class {
            AdapterClass::Lavapipe => 16,
            _ => 64,
        };
        Ok(KernelPlan::single(
            TRACK
                .dispatch(inputs[0].dtype, &params)
                .constant("WG", wg as f64)
                .constant("REFINE", self.refine as f64)
                .bind(Bind::input(0))
                .bind(Bind::input(1))
                .bind(Bind::output(0))
                .bind(Bind::output(1))
                .workgroups(grid(gpu, n.div_ceil(wg as usize) as u64)),
        ))
    }

    fn cpu(&self, inputs: &[&HostTensor]) -> Result<Vec<HostTensor>> {
        let pyr = inputs[0];
        let pts = inputs[1];
        let n = pts.shape[0];
        let mut tracks = vec![0.0f32; n * self.frames * 2];
        let mut vis = vec![0.0f32; n * self.frames];
        let ctx = CpuTracker {
            op: self,
            pyr: &pyr.data,
            layout: self.layout().0,
        };
        for i in 0..n {
            let p0 = [pts.data[2 * i], pts.data[2 * i + 1]];
            let (tr, vi) = ctx.track(p0);
            tracks[i * self.frames * 2..(i + 1) * self.frames * 2].copy_from_slice(&tr);
            vis[i * self.frames..(i + 1) * self.frames].copy_from_slice(&vi);
        }
        Ok(vec![
            HostTensor {
                shape: vec![n, self.frames, 2],
                data: tracks,
            },
            HostTensor {
                shape: vec![n, self.frames],
                data: vis,
            },
        ])
    }

    fn cost(&self, inputs: &[TensorDesc], outputs: &[TensorDesc]) -> Cost {
        let n = inputs[1].shape[0] as f64;
        let pd = (2 * PR + 1) as f64;
        let per_patch = pd * pd * self.channels as f64 * 4.0;
        let coarse = ((2 * self.radius + 1) as f64).powi(2);
        let fine = ((2 * self.refine + 1) as f64).powi(2) * (self.levels - 1) as f64 + 5.0;
        // Forward and backward match per frame after the first.
        let flops = n * (self.frames.max(1) - 1) as f64 * 2.0 * (coarse + fine) * per_patch;
        Cost {
            flops,
            ..Cost::memory(inputs, outputs)
        }
    }
}

/// The CPU reference of the tracking kernel, the same algorithm step by step.
struct CpuTracker<'a> {
    op: &'a PatchTrack,
    pyr: &'a [f32],
    layout: Vec<[usize; 3]>,
}

impl CpuTracker<'_> {
    fn px(&self, l: usize, f: usize, c: usize, x: i32, y: i32) -> f32 {
        let [off, w, h] = self.layout[l];
        let xc = x.clamp(0, w as i32 - 1) as usize;
        let yc = y.clamp(0, h as i32 - 1) as usize;
        let plane = f * self.op.channels + c;
        self.pyr[off + plane * w * h + yc * w + xc]
    }

    fn bilinear(&self, l: usize, f: usize, c: usize, p: [f32; 2]) -> f32 {
        let (bx, by) = (p[0].floor(), p[1].floor());
        let (tx, ty) = (p[0] - bx, p[1] - by);
        let (x, y) = (bx as i32, by as i32);
        let mix = |a: f32, b: f32, t: f32| a * (1.0 - t) + b * t;
        let top = mix(self.px(l, f, c, x, y), self.px(l, f, c, x + 1, y), tx);
        let bot = mix(
            self.px(l, f, c, x, y + 1),
            self.px(l, f, c, x + 1, y + 1),
            tx,
        );
        mix(top, bot, ty)
    }

    fn template(&self, l: usize, f: usize, centre: [f32; 2]) -> Vec<f32> {
        let mut t = Vec::new();
        for c in 0..self.op.channels.min(MAX_C) {
            for dy in -PR..=PR {
                for dx in -PR..=PR {
                    t.push(self.bilinear(l, f, c, [centre[0] + dx as f32, centre[1] + dy as f32]));
                }
            }
        }
        t
    }

    fn patch_cost(&self, tpl: &[f32], l: usize, f: usize, x: i32, y: i32) -> f32 {
        let mut s = 0.0f32;
        let mut k = 0;
        for c in 0..self.op.channels.min(MAX_C) {
            for dy in -PR..=PR {
                for dx in -PR..=PR {
                    let d = self.px(l, f, c, x + dx, y + dy) - tpl[k];
                    s += (d * d).min(TRUNC);
                    k += 1;
                }
            }
        }
        s
    }

    fn match_point(&self, fa: usize, pa: [f32; 2], fb: usize, init: [f32; 2]) -> ([f32; 2], f32) {
        let still = [init[0].round(), init[1].round()];
        if still == init {
            let tpl = self.template(0, fa, pa);
            let s = self.patch_cost(&tpl, 0, fb, still[0] as i32, still[1] as i32);
            if s <= STILL_COST {
                return (init, s);
            }
        }
        let mut est = init;
        let mut best_cost = 0.0;
        for l in (0..self.op.levels).rev() {
            let tpl = self.template(l, fa, to_level(pa, l));
            let pred = to_level(est, l);
            let c = [pred[0].round() as i32, pred[1].round() as i32];
            let r = if l == self.op.levels - 1 {
                self.op.radius as i32
            } else {
                self.op.refine as i32
            };
            let mut best = c;
            best_cost = f32::INFINITY;
            for dy in -r..=r {
                for dx in -r..=r {
                    let q = [c[0] + dx, c[1] + dy];
                    let off = [q[0] as f32 - pred[0], q[1] as f32 - pred[1]];
                    let cost = self.patch_cost(&tpl, l, fb, q[0], q[1])
                        + self.op.prior * (off[0] * off[0] + off[1] * off[1]);
                    if cost < best_cost {
                        best_cost = cost;
                        best = q;
                    }
                }
            }
            let mut sub = [0.0f32; 2];
            if l == 0 {
                let pc = |x: i32, y: i32| self.patch_cost(&tpl, 0, fb, x, y);
                let c00 = pc(best[0], best[1]);
                sub = [
                    parabola(pc(best[0] - 1, best[1]), c00, pc(best[0] + 1, best[1])),
                    parabola(pc(best[0], best[1] - 1), c00, pc(best[0], best[1] + 1)),
                ];
                best_cost = c00;
            }
            est = from_level([best[0] as f32 + sub[0], best[1] as f32 + sub[1]], l);
        }
        (est, best_cost)
    }

    fn track(&self, p0: [f32; 2]) -> (Vec<f32>, Vec<f32>) {
        if p0[0] < 0.0 {
            let mut vi = vec![0.0; self.op.frames];
            vi[0] = 1.0;
            return (p0.repeat(self.op.frames), vi);
        }
        let npx = ((2 * PR + 1) * (2 * PR + 1)) as f32 * self.op.channels.min(MAX_C) as f32;
        let mut tr = vec![p0[0], p0[1]];
        let mut vi = vec![1.0];
        let mut last = p0;
        for f in 1..self.op.frames {
            let (fwd, cost) = self.match_point(0, p0, f, last);
            let (bwd, _) = self.match_point(f, fwd, 0, fwd);
            let fb = ((bwd[0] - p0[0]).powi(2) + (bwd[1] - p0[1]).powi(2)).sqrt();
            let visible = fb <= self.op.fb_thresh && cost / npx <= self.op.cost_thresh;
            tr.extend_from_slice(&fwd);
            vi.push(if visible { 1.0 } else { 0.0 });
            if visible {
                last = fwd;
            }
        }
        (tr, vi)
    }
}

fn to_level(p: [f32; 2], l: usize) -> [f32; 2] {
    let s = (1u32 << l) as f32;
    [(p[0] + 0.5) / s - 0.5, (p[1] + 0.5) / s - 0.5]
}

fn from_level(p: [f32; 2], l: usize) -> [f32; 2] {
    let s = (1u32 << l) as f32;
    [(p[0] + 0.5) * s - 0.5, (p[1] + 0.5) * s - 0.5]
}

fn parabola(cm: f32, c0: f32, cp: f32) -> f32 {
    let den = cm - 2.0 * c0 + cp;
    if den <= 1e-12 {
        return 0.0;
    }
    (0.5 * (cm - cp) / den).clamp(-0.5, 0.5)
}
