//! Label-free active regions (ARDuP §3.2): track an M x M grid from x0 through the clip, keep
//! the points whose mean per-frame displacement exceeds tau, prompt a segmentation of x0 with
//! them, drop the robot arm, and write o = x0 * M + white * (1 - M).
//!
//! Default route, all from the video, in two GPU submits per batch of clips ([`label_batch`]):
//! colour region labelling of x0 by union-find ([`crate::ops::ccl`]); then, from the regions,
//! patch tracking of the grid points off the table ([`crate::ops::flow`]) and region matching
//! ([`crate::ops::region_match`]) in one graph; region selection runs on the CPU ([`region`]).
//! Import routes: tracks from Co-Tracker or any tracker, masks from SAM or any segmenter
//! ([`io`]).
//!
//! tau is given in pixels at a 256 x 256 reference resolution and scales linearly with the clip's
//! longer side: tau_eff = tau * max(H, W) / 256 (0.5 px at the suite's default 64 x 64). The
//! suite's clips are 7 frames, one per coarse action, and the object moves in only one or two of
//! the 6 steps, so its mean per-frame displacement is its move over 6; at 2 px per step at 64 px
//! a move to the next peg or pad (about 10 px) would not count. Stating tau at 256 px keeps the
//! paper's 2 px at a size near its frames and lets such moves through; selection does not rest on
//! tau alone (regions must leave their place and reappear where the frame changed).
//!
//! No moving point (or nothing left after dropping the arm) gives an empty mask and an all-white
//! o, with a warning. The trainer treats an all-white o as "no active region": the active-region
//! generator is trained on it like any other target (ARDuP's planner then falls back to what the
//! no-active-region ablation does), so such episodes are kept, not dropped.

pub mod clip;
pub mod io;
pub mod motion;
pub mod region;
pub mod score;
pub mod track;
pub mod trajectories;
pub mod viz;

use crate::error::Result;
use crate::ops::region_match::RegionMatch;
use clip::{grid_points, Clip};
use track::{GpuLabeller, Motion, MotionJob};
use trajectories::Tracks;

/// Reference resolution (longer side, px) at which tau is stated.
pub const TAU_REFERENCE: usize = 256;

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

/// What a clip needs from the GPU, prepared from its x0 regions: the grid, which grid points are
/// tracked, and the regions to match.
struct Prepared {
    grid: Vec<[f32; 2]>,
    off_table: Vec<usize>,
    op: RegionMatch,
    table: motion::RegionTable,
}

/// Points on the table are not tracked: the table is never prompted, so their tracks could not
/// change the mask (they are reported standing still), and leaving them out packs the
/// tracker's work into few workgroups.
fn prepare(clip: &Clip, cfg: &LabelConfig, labels: &[u32]) -> Prepared {
    let grid = grid_points(cfg.grid, clip.h, clip.w);
    let cand = region::candidates(clip, labels);
    let on_table = |p: &[f32; 2]| cand.ids[p[1] as usize * clip.w + p[0] as usize] == cand.table;
    let off_table = (0..grid.len()).filter(|&i| !on_table(&grid[i])).collect();
    let op = RegionMatch::for_size(clip.h, clip.w);
    let table = motion::region_table(&cand.ids, clip.w, &cand.ids_to_match, &cand.colours, &op);
    Prepared {
        grid,
        off_table,
        op,
        table,
    }
}

/// The grid's trajectories: the point tracker's, replaced by region motion inside every x0
/// region that could be an object.
fn grid_tracks(clip: &Clip, p: &Prepared, m: &Motion) -> Tracks {
    let mut tracks = Tracks::still(&p.grid, clip.t);
    for (j, &i) in p.off_table.iter().enumerate() {
        tracks.set_point(i, &m.tracks, j);
    }
    let motions = motion::region_motions(&m.best, clip.t, &p.table, &p.op);
    motion::inherit(&mut tracks, clip, &p.table, &motions);
    tracks
}

fn job<'c>(clip: &'c Clip, p: &Prepared) -> MotionJob<'c> {
    MotionJob {
        clip,
        queries: p.off_table.iter().map(|&i| p.grid[i]).collect(),
        table: p.table.clone(),
    }
}

fn select(clip: &Clip, cfg: &LabelConfig, labels: &[u32], tracks: Tracks) -> Labelled {
    let points: Vec<[f32; 2]> = (0..tracks.n).map(|i| tracks.at(i, 0)).collect();
    let moving = moving_points(&tracks, cfg.tau_px(clip.h, clip.w));
    let r = region::active_mask(clip, labels, &points, &moving);
    Labelled {
        points,
        tracks,
        moving,
        mask: r.mask,
        arm: r.arm,
    }
}

/// Labels clips of one shape with the GPU tracker and segmenter, two submits for the whole batch
/// (regions, then tracking and matching) whatever its size.
pub fn label_batch(
    gpu: &mut GpuLabeller,
    clips: &[&Clip],
    cfg: &LabelConfig,
) -> Result<Vec<Labelled>> {
    let labels = gpu.regions(clips)?;
    let prepared: Vec<Prepared> = clips
        .iter()
        .zip(&labels)
        .map(|(c, l)| prepare(c, cfg, l))
        .collect();
    let jobs: Vec<MotionJob> = clips
        .iter()
        .zip(&prepared)
        .map(|(c, p)| job(c, p))
        .collect();
    let capacity = cfg.grid * cfg.grid;
    let motions = gpu.motions(&jobs, capacity)?;
    Ok(clips
        .iter()
        .zip(&labels)
        .zip(prepared.iter().zip(&motions))
        .map(|((c, l), (p, m))| select(c, cfg, l, grid_tracks(c, p, m)))
        .collect())
}

/// Labels one clip. `tracks` and `labels` replace the GPU tracker and segmenter when given.
pub fn label_clip(
    gpu: &mut GpuLabeller,
    clip: &Clip,
    cfg: &LabelConfig,
    tracks: Option<Tracks>,
    labels: Option<Vec<u32>>,
) -> Result<Labelled> {
    let labels = match labels {
        Some(l) => l,
        None => gpu.regions(&[clip])?.remove(0),
    };
    let tracks = match tracks {
        Some(t) => t,
        None => {
            let p = prepare(clip, cfg, &labels);
            let m = gpu
                .motions(&[job(clip, &p)], cfg.grid * cfg.grid)?
                .remove(0);
            grid_tracks(clip, &p, &m)
        }
    };
    Ok(select(clip, cfg, &labels, tracks))
}
