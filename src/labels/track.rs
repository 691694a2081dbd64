//! GPU side of the pipeline: one compiled graph per clip shape that builds the pyramid, tracks
//! the query grid and labels x0's colour regions, reused for every clip of that shape.

use super::clip::Clip;
use super::motion::{RegionTable, MAX_REGIONS};
use crate::error::{Error, Result};
use crate::gpu::Gpu;
use crate::graph::{Executable, Graph};
use crate::ops::ccl::Ccl;
use crate::ops::flow::{PatchTrack, Pyramid};
use crate::ops::region_match::{RegionMatch, TABLE_COLS};
use crate::tensor::{HostTensor, TensorDesc};
use std::collections::HashMap;
use std::path::Path;

/// Trajectories [N, T] of (x, y) and visibility [N, T], point-major.
#[derive(Debug, Clone, PartialEq)]
pub struct Tracks {
    pub n: usize,
    pub t: usize,
    pub xy: Vec<[f32; 2]>,
    pub vis: Vec<bool>,
}

impl Tracks {
    pub fn at(&self, i: usize, f: usize) -> [f32; 2] {
        self.xy[i * self.t + f]
    }

    pub fn visible(&self, i: usize, f: usize) -> bool {
        self.vis[i * self.t + f]
    }

    /// Mean per-frame displacement of point i: the path through its visible positions divided by
    /// the T - 1 frame steps (an occluded stretch counts as the straight jump across it).
    pub fn mean_displacement(&self, i: usize) -> f32 {
        let mut last = self.at(i, 0);
        let mut path = 0.0;
        for f in 1..self.t {
            if self.visible(i, f) {
                let p = self.at(i, f);
                path += ((p[0] - last[0]).powi(2) + (p[1] - last[1]).powi(2)).sqrt();
                last = p;
            }
        }
        path / (self.t.max(2) - 1) as f32
    }

    /// Every point standing still and visible throughout `t` frames.
    pub fn still(points: &[[f32; 2]], t: usize) -> Tracks {
        Tracks {
            n: points.len(),
            t,
            xy: points.iter().flat_map(|&p| std::iter::repeat_n(p, t)).collect(),
            vis: vec![true; points.len() * t],
        }
    }

    /// Copies point `j` of `from` into point `i`.
    pub fn set_point(&mut self, i: usize, from: &Tracks, j: usize) {
        let t = self.t;
        self.xy[i * t..(i + 1) * t].copy_from_slice(&from.xy[j * t..(j + 1) * t]);
        self.vis[i * t..(i + 1) * t].copy_from_slice(&from.vis[j * t..(j + 1) * t]);
    }

    fn from_host(tr: &HostTensor, vis: &HostTensor) -> Tracks {
        let (n, t) = (vis.shape[0], vis.shape[1]);
        Tracks {
            n,
            t,
            xy: tr.data.chunks_exact(2).map(|c| [c[0], c[1]]).collect(),
            vis: vis.data.iter().map(|&v| v > 0.5).collect(),
        }
    }
}

/// Colour distance (per channel, on [0, 1] values) under which neighbouring x0 pixels belong to
/// one region: flat-shaded objects are exactly uniform inside, while an object's anti-aliased rim
/// steps by about half its contrast to the table, so small steps join and edges separate.
pub const REGION_THRESH: f32 = 4.0 / 255.0;

/// Per-shape compiled graphs on one device.
pub struct GpuLabeller<'a> {
    gpu: &'a Gpu,
    trackers: HashMap<(usize, usize, usize, usize), Executable>,
    segmenters: HashMap<(usize, usize), Executable>,
    matchers: HashMap<(usize, usize, usize), Executable>,
}

/// Search radius of the point tracker at its coarsest level. Region matching finds the long
/// moves of objects, so the tracker only needs to follow the rest locally, which keeps it cheap.
const TRACK_RADIUS: usize = 3;

impl<'a> GpuLabeller<'a> {
    pub fn new(gpu: &'a Gpu) -> Self {
        GpuLabeller {
            gpu,
            trackers: HashMap::new(),
            segmenters: HashMap::new(),
            matchers: HashMap::new(),
        }
    }

    fn tracker(&mut self, t: usize, h: usize, w: usize, n: usize) -> Result<&Executable> {
        let key = (t, h, w, n);
        if !self.trackers.contains_key(&key) {
            let op = PatchTrack {
                radius: TRACK_RADIUS,
                ..PatchTrack::new(t, 3, h, w)
            };
            let mut g = Graph::new();
            let frames = g.input("frames", TensorDesc::f32([t, 3, h, w]));
            let points = g.input("points", TensorDesc::f32([n, 2]));
            let pyr = g.op("pyramid", Pyramid { levels: op.levels }, &[frames])?;
            let outs = g.op_multi("track", op, &[pyr, points])?;
            g.output("tracks", outs[0]);
            g.output("vis", outs[1]);
            self.trackers.insert(key, g.compile(self.gpu)?);
        }
        Ok(&self.trackers[&key])
    }

    fn segmenter(&mut self, h: usize, w: usize) -> Result<&Executable> {
        if !self.segmenters.contains_key(&(h, w)) {
            let mut g = Graph::new();
            let x0 = g.input("x0", TensorDesc::f32([1, 3, h, w]));
            let op = Ccl {
                thresh: REGION_THRESH,
                skip_zero: false,
            };
            let regions = g.op("regions", op, &[x0])?;
            g.output("regions", regions);
            self.segmenters.insert((h, w), g.compile(self.gpu)?);
        }
        Ok(&self.segmenters[&(h, w)])
    }

    fn matcher(&mut self, t: usize, h: usize, w: usize) -> Result<&Executable> {
        if !self.matchers.contains_key(&(t, h, w)) {
            let mut g = Graph::new();
            let frames = g.input("frames", TensorDesc::f32([t, 3, h, w]));
            let labels = g.input("labels", TensorDesc::f32([h, w]));
            let table = g.input("table", TensorDesc::f32([MAX_REGIONS, TABLE_COLS]));
            let op = RegionMatch::for_size(h, w);
            let counts = g.op("match", op, &[frames, labels, table])?;
            g.output("best", counts);
            self.matchers.insert((t, h, w), g.compile(self.gpu)?);
        }
        Ok(&self.matchers[&(t, h, w)])
    }

    /// The [`RegionMatch`] summary [T, MAX_REGIONS, 3] of `tbl`'s regions through the clip.
    pub fn match_regions(&mut self, clip: &Clip, tbl: &RegionTable) -> Result<Vec<f32>> {
        let gpu = self.gpu;
        let (h, w) = (clip.h, clip.w);
        let exec = self.matcher(clip.t, h, w)?;
        exec.set_input(gpu, "frames", &clip.planar())?;
        exec.set_input(gpu, "labels", &HostTensor::new([h, w], tbl.labels.clone())?)?;
        let table = HostTensor::new([MAX_REGIONS, TABLE_COLS], tbl.table.clone())?;
        exec.set_input(gpu, "table", &table)?;
        exec.run(gpu)?;
        Ok(exec.output("best")?.download(gpu)?.data)
    }

    /// Tracks `points` (x0 positions) through the clip, on a graph for `capacity` points (at
    /// least `points.len()`; the rest is padding), so clips tracking fewer points share it.
    pub fn track(&mut self, clip: &Clip, points: &[[f32; 2]], capacity: usize) -> Result<Tracks> {
        let gpu = self.gpu;
        let n = capacity.max(points.len()).max(1);
        let exec = self.tracker(clip.t, clip.h, clip.w, n)?;
        let mut pts: Vec<f32> = points.iter().flatten().copied().collect();
        pts.resize(2 * n, -1.0);
        exec.set_input(gpu, "frames", &clip.planar())?;
        exec.set_input(gpu, "points", &HostTensor::new([n, 2], pts)?)?;
        exec.run(gpu)?;
        let tr = exec.output("tracks")?.download(gpu)?;
        let vis = exec.output("vis")?.download(gpu)?;
        let mut tracks = Tracks::from_host(&tr, &vis);
        tracks.n = points.len();
        tracks.xy.truncate(points.len() * clip.t);
        tracks.vis.truncate(points.len() * clip.t);
        Ok(tracks)
    }

    /// x0's colour regions as row-major labels (see [`Ccl`]).
    pub fn regions(&mut self, clip: &Clip) -> Result<Vec<u32>> {
        let gpu = self.gpu;
        let exec = self.segmenter(clip.h, clip.w)?;
        exec.set_input(gpu, "x0", &clip.first_planar())?;
        exec.run(gpu)?;
        let labels = exec.output("regions")?.download(gpu)?;
        Ok(labels.data.iter().map(|&v| v as u32).collect())
    }
}

/// Imported tracks for a clip: Co-Tracker layout [T, N, 2] plus visibility [T, N] (all visible
/// when absent), transposed to point-major.
pub fn tracks_from_tn(
    path: &Path,
    xy: &[f32],
    vis: Option<&[f32]>,
    t: usize,
    n: usize,
) -> Result<Tracks> {
    if xy.len() != t * n * 2 || vis.is_some_and(|v| v.len() != t * n) {
        return Err(Error::file(
            path,
            format!("tracks must be [T, N, 2] with visibility [T, N]; T={t}, N={n} do not fit"),
        ));
    }
    let mut out = Tracks {
        n,
        t,
        xy: vec![[0.0; 2]; n * t],
        vis: vec![true; n * t],
    };
    for f in 0..t {
        for i in 0..n {
            out.xy[i * t + f] = [xy[2 * (f * n + i)], xy[2 * (f * n + i) + 1]];
            if let Some(v) = vis {
                out.vis[i * t + f] = v[f * n + i] > 0.5;
            }
        }
    }
    Ok(out)
}
