//! How far an object turned between two frames ([`TurnMatch`]): rotational template matching of
//! the object's colour mask around the pick in the first frame against the mask around the place
//! in the last.
//!
//! At 64 px a carried object is 5-13 px wide; a network reading whole frames (or the IDM's
//! frame pairs) does not find its turn, but its silhouette does: rotating the first frame's mask
//! about its centroid onto the last frame's and keeping the best of all turns reads it to a few
//! degrees (weights/README, "Reading the turn"). Symmetric objects score equally at each of their
//! equivalent turns, and any of them places the object the same way.

use bytemuck::Zeroable;

use super::contract::{uniform_struct, Kernel, KernelContract};
use super::{common_dtype, expect_inputs, frame_pair_dims, grid, Bind, Cost, KernelPlan, Op};
use crate::error::{Error, Result};
use crate::gpu::BindingKind::{ReadOnly, ReadWrite};
use crate::gpu::Gpu;
use crate::tensor::{DType, HostTensor, TensorDesc};

const SHADER: &str = "turn_match";
/// Threads per clip.
const WG: u32 = 64;
/// Widest window (pixels per side) the kernel's workgroup arrays hold.
pub const MAX_SIDE: usize = 40;

uniform_struct! {
    struct Params {
        clips: u32,
        h: u32,
        w: u32,
        angles: u32,
        side: u32,
        _pad0: u32,
        _pad1: u32,
        _pad2: u32,
        radius: f32,
        inv_two_sigma2: f32,
        keep: f32,
        _pad3: f32,
    }
}

/// first, last, points, scores.
const SCORES: Kernel<Params> = Kernel::new(
    SHADER,
    "turn_scores",
    &[ReadOnly, ReadOnly, ReadOnly, ReadWrite],
);

pub const KERNELS: &[KernelContract] = &[SCORES.contract()];

/// Inputs: `first` and `last` images [B, 3, H, W] (any colour units, `sigma` in the same), and
/// `points` [B, 4]: the pick (x, y) in `first` and the place (x, y) in `last`, in pixels, pixel
/// (i, j) centred at (i + 0.5, j + 0.5). Output f32 [B, angles]: the match score of each turn
/// theta_j = -pi + 2 pi j / angles (radians, counter-clockwise in image x-right, y-down
/// coordinates, which is the world's yaw sense: x is the column, y the row).
///
/// Each frame's mask is exp(-|rgb - c|^2 / (2 sigma^2)) with c the (bilinear) colour under its
/// point, on the pixels whose centres are within `radius` of the point; the first mask's pixels
/// above `keep` are the template, rotated about the first mask's centroid onto the second's, and
/// the second mask is sampled bilinearly (zero outside its window). A clip whose masks are both
/// empty scores 0 everywhere.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TurnMatch {
    pub radius: f32,
    pub sigma: f32,
    pub angles: usize,
    pub keep: f32,
}

impl TurnMatch {
    /// The settings measured on the training suite's validation clips, for images in [-1, 1] of
    /// side `size` (objects scale with the image).
    pub fn for_size(size: usize) -> TurnMatch {
        TurnMatch {
            radius: 8.0 * size as f32 / 64.0,
            sigma: 45.0 / 127.5,
            angles: 360,
            keep: 0.05,
        }
    }

    /// Pixels per window side: every pixel centre within `radius` of any point.
    pub fn side(&self) -> usize {
        (2.0 * self.radius).floor() as usize + 2
    }

    /// Turn (radians) of angle index `j`, as the kernel computes it.
    pub fn angle(&self, j: usize) -> f32 {
        -std::f32::consts::PI + 2.0 * std::f32::consts::PI * j as f32 / self.angles as f32
    }

    /// The best-scoring turn of one clip's scores (the first of equal maxima), or None when
    /// nothing matched (both masks empty, or no overlap at any turn).
    pub fn best(&self, scores: &[f32]) -> Option<f32> {
        let (j, &top) = scores
            .iter()
            .enumerate()
            .fold(
                (0, &f32::NEG_INFINITY),
                |b, s| if *s.1 > *b.1 { s } else { b },
            );
        (top > 0.0).then(|| self.angle(j))
    }

    fn dims(&self, inputs: &[TensorDesc]) -> Result<(usize, usize, usize)> {
        let name = self.name();
        let dims = frame_pair_dims(
            name,
            inputs,
            (4, "points (pick x, y, place x, y)"),
            (self.radius, self.side(), MAX_SIDE),
        )?;
        if self.angles == 0 || self.sigma.is_nan() || self.sigma <= 0.0 {
            return Err(Error::shape(
                name,
                format!(
                    "expected angles >= 1 and sigma > 0, found {} and {}",
                    self.angles, self.sigma
                ),
            ));
        }
        Ok(dims)
    }

    fn params(&self, (clips, h, w): (usize, usize, usize)) -> Params {
        Params {
            clips: clips as u32,
            h: h as u32,
            w: w as u32,
            angles: self.angles as u32,
            side: self.side() as u32,
            radius: self.radius,
            inv_two_sigma2: 1.0 / (2.0 * self.sigma * self.sigma),
            keep: self.keep,
            ..Zeroable::zeroed()
        }
    }
}

impl Op for TurnMatch {
    fn name(&self) -> &'static str {
        "turn_match"
    }

    fn infer(&self, inputs: &[TensorDesc]) -> Result<Vec<TensorDesc>> {
        expect_inputs(self.name(), inputs, 3)?;
        common_dtype(self.name(), inputs)?;
        let (b, _, _) = self.dims(inputs)?;
        Ok(vec![TensorDesc::new([b, self.angles], DType::F32)])
    }

    fn plan(&self, gpu: &Gpu, inputs: &[TensorDesc], _: &[TensorDesc]) -> Result<KernelPlan> {
        let dims = self.dims(inputs)?;
        Ok(KernelPlan::single(
            SCORES
                .dispatch(inputs[0].dtype, &self.params(dims))
                .constant("WG", WG as f64)
                .workgroups(grid(gpu, dims.0 as u64))
                .bind(Bind::input(0))
                .bind(Bind::input(1))
                .bind(Bind::input(2))
                .bind(Bind::output(0)),
        ))
    }

    fn cpu(&self, inputs: &[&HostTensor]) -> Result<Vec<HostTensor>> {
        let descs: Vec<TensorDesc> = inputs.iter().map(|x| x.desc(DType::F32)).collect();
        let (b, h, w) = self.dims(&descs)?;
        let p = self.params((b, h, w));
        let mut out = Vec::with_capacity(b * self.angles);
        for clip in 0..b {
            let frame = clip * 3 * h * w..(clip + 1) * 3 * h * w;
            let pts = &inputs[2].data[4 * clip..4 * clip + 4];
            let a = Mask::new(&p, &inputs[0].data[frame.clone()], [pts[0], pts[1]]);
            let m = Mask::new(&p, &inputs[1].data[frame], [pts[2], pts[3]]);
            out.extend((0..self.angles).map(|j| self.score(&a, &m, j)));
        }
        Ok(vec![HostTensor::new([b, self.angles], out)?])
    }

    fn cost(&self, inputs: &[TensorDesc], outputs: &[TensorDesc]) -> Cost {
        let cells = (self.side() * self.side()) as f64;
        Cost {
            flops: outputs[0].numel() as f64 * cells * 20.0,
            ..Cost::memory(inputs, outputs)
        }
    }
}

impl TurnMatch {
    /// The kernel's score of turn `j`: the same loop, in the same order.
    fn score(&self, a: &Mask, b: &Mask, j: usize) -> f32 {
        if !(a.sum > 0.0 && b.sum > 0.0) {
            return 0.0;
        }
        let (s, c) = self.angle(j).sin_cos();
        let side = a.side;
        let mut acc = 0.0f32;
        for (k, &wa) in a.cells.iter().enumerate() {
            if wa <= self.keep {
                continue;
            }
            let dx = (k % side) as f32 + 0.5 - a.centroid[0];
            let dy = (k / side) as f32 + 0.5 - a.centroid[1];
            let x = c * dx - s * dy + b.centroid[0] - 0.5;
            let y = s * dx + c * dy + b.centroid[1] - 0.5;
            let (x0, y0) = (x.floor(), y.floor());
            let (fx, fy) = (x - x0, y - y0);
            let (i, jj) = (x0 as i64, y0 as i64);
            let v = (b.at(i, jj) * (1.0 - fx) + b.at(i + 1, jj) * fx) * (1.0 - fy)
                + (b.at(i, jj + 1) * (1.0 - fx) + b.at(i + 1, jj + 1) * fx) * fy;
            acc += wa * v;
        }
        acc
    }
}

/// One frame's soft colour mask on the window around its point, window-local centroid and sum.
struct Mask {
    side: usize,
    cells: Vec<f32>,
    centroid: [f32; 2],
    sum: f32,
}

impl Mask {
    fn new(p: &Params, image: &[f32], [u, v]: [f32; 2]) -> Mask {
        let (h, w, side) = (p.h as usize, p.w as usize, p.side as usize);
        let at = |c: usize, x: usize, y: usize| image[(c * h + y) * w + x];
        let colour = |c: usize| {
            let x = (u - 0.5).clamp(0.0, (w - 1) as f32);
            let y = (v - 0.5).clamp(0.0, (h - 1) as f32);
            let (x0, y0) = (x.floor() as usize, y.floor() as usize);
            let (x1, y1) = ((x0 + 1).min(w - 1), (y0 + 1).min(h - 1));
            let (fx, fy) = (x - x0 as f32, y - y0 as f32);
            (at(c, x0, y0) * (1.0 - fx) + at(c, x1, y0) * fx) * (1.0 - fy)
                + (at(c, x0, y1) * (1.0 - fx) + at(c, x1, y1) * fx) * fy
        };
        let col = [colour(0), colour(1), colour(2)];
        let (ox, oy) = ((u - p.radius).floor() as i64, (v - p.radius).floor() as i64);
        let weight = |ci: usize, cj: usize| {
            let (i, j) = (ox + ci as i64, oy + cj as i64);
            if i < 0 || j < 0 || i >= w as i64 || j >= h as i64 {
                return 0.0;
            }
            let (du, dv) = (i as f32 + 0.5 - u, j as f32 + 0.5 - v);
            if du * du + dv * dv >= p.radius * p.radius {
                return 0.0;
            }
            let d2: f32 = (0..3)
                .map(|c| {
                    let e = at(c, i as usize, j as usize) - col[c];
                    e * e
                })
                .fold(0.0, |s, e| s + e);
            (-d2 * p.inv_two_sigma2).exp()
        };
        let cells: Vec<f32> = (0..side * side)
            .map(|k| weight(k % side, k / side))
            .collect();
        let (mut s, mut sx, mut sy) = (0.0f32, 0.0f32, 0.0f32);
        for (k, &m) in cells.iter().enumerate() {
            s += m;
            sx += m * ((k % side) as f32 + 0.5);
            sy += m * ((k / side) as f32 + 0.5);
        }
        Mask {
            side,
            cells,
            centroid: [sx / s.max(1e-30), sy / s.max(1e-30)],
            sum: s,
        }
    }

    fn at(&self, i: i64, j: i64) -> f32 {
        let side = self.side as i64;
        if i < 0 || j < 0 || i >= side || j >= side {
            return 0.0;
        }
        self.cells[(j * side + i) as usize]
    }
}
