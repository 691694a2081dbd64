//! Label-free active regions (ARDuP §3.2): track an M x M grid from x0 through the clip, keep
//! the points whose mean per-frame displacement exceeds tau, prompt a segmentation of x0 with
//! them, drop the robot arm, and write o = x0 * M + white * (1 - M).
//!
//! Default route, all from the video: GPU patch tracking ([`crate::ops::flow`]), GPU colour
//! region labelling by union-find ([`crate::ops::ccl`]), and region selection on the CPU
//! ([`region`]). Import routes: tracks from Co-Tracker or any tracker, masks from SAM or any
//! segmenter ([`io`]).
//!
//! tau is given in pixels at the 64 x 64 reference resolution (the suite's default) and scales
//! linearly with the clip's longer side: tau_eff = tau * max(H, W) / 64.
//!
//! No moving point (or nothing left after dropping the arm) gives an empty mask and an all-white
//! o, with a warning. The trainer treats an all-white o as "no active region": the active-region
//! generator is trained on it like any other target (ARDuP's planner then falls back to what the
//! no-active-region ablation does), so such episodes are kept, not dropped.

pub mod clip;
pub mod io;
pub mod region;
pub mod score;
pub mod track;
pub mod viz;

use crate::error::Result;
use clip::{grid_points, Clip};
use track::{GpuLabeller, Tracks};

/// Reference resolution (longer side, px) at which tau is stated.
pub const TAU_REFERENCE: usize = 64;

#[derive(Debug, Clone)]
pub struct LabelConfig {
    pub grid: usize,
    pub tau: f32,
}

impl Default for LabelConfig {
    fn default() -> Self {
        LabelConfig { grid: 60, tau: 2.0 }
    }
}

impl LabelConfig {
    pub fn tau_px(&self, h: usize, w: usize) -> f32 {
        self.tau * h.max(w) as f32 / TAU_REFERENCE as f32
    }
}

/// Everything one clip's labelling produced.
#[derive(Debug, Clone)]
pub struct Labelled {
    pub points: Vec<[f32; 2]>,
    pub tracks: Tracks,
    pub moving: Vec<bool>,
    pub mask: Vec<u8>,
    pub arm: Vec<u8>,
}

impl Labelled {
    pub fn is_empty(&self) -> bool {
        self.mask.iter().all(|&m| m == 0)
    }
}

/// Points whose mean per-frame displacement exceeds tau (scaled to the clip).
pub fn moving_points(tracks: &Tracks, tau_px: f32) -> Vec<bool> {
    (0..tracks.n)
        .map(|i| tracks.mean_displacement(i) > tau_px)
        .collect()
}

/// Labels one clip. `tracks` and `labels` replace the GPU tracker and segmenter when given.
pub fn label_clip(
    gpu: &mut GpuLabeller,
    clip: &Clip,
    cfg: &LabelConfig,
    tracks: Option<Tracks>,
    labels: Option<Vec<u32>>,
) -> Result<Labelled> {
    let tracks = match tracks {
        Some(t) => t,
        None => gpu.track(clip, &grid_points(cfg.grid, clip.h, clip.w))?,
    };
    let points: Vec<[f32; 2]> = (0..tracks.n).map(|i| tracks.at(i, 0)).collect();
    let labels = match labels {
        Some(l) => l,
        None => gpu.regions(clip)?,
    };
    let moving = moving_points(&tracks, cfg.tau_px(clip.h, clip.w));
    let r = region::active_mask(clip, &labels, &points, &moving);
    Ok(Labelled {
        points,
        tracks,
        moving,
        mask: r.mask,
        arm: r.arm,
    })
}
