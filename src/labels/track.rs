//! GPU side of the pipeline: one compiled graph per clip shape that builds the pyramid, tracks
//! the query grid and labels x0's colour regions, reused for every clip of that shape.

use super::clip::Clip;
use super::motion::{RegionTable, MAX_REGIONS};
use super::trajectories::Tracks;
use crate::error::{Error, Result};
use crate::gpu::Gpu;
use crate::graph::{Executable, Graph};
use crate::ops::ccl::Ccl;
use crate::ops::flow::{PatchTrack, Pyramid};
use crate::ops::region_match::{RegionMatch, TABLE_COLS};
use crate::tensor::{HostTensor, TensorDesc};
use std::collections::HashMap;

/// Colour distance (per channel, on [0, 1] values) under which neighbouring x0 pixels belong to
/// one region: flat-shaded objects are exactly uniform inside, while an object's anti-aliased rim
/// steps by about half its contrast to the table, so small steps join and edges separate.
pub const REGION_THRESH: f32 = 4.0 / 255.0;

/// Per-shape (and per batch size) compiled graphs on one device.
pub struct GpuLabeller<'a> {
    gpu: &'a Gpu,
    motion: HashMap<(usize, usize, usize, usize, usize), Executable>,
    segmenters: HashMap<(usize, usize, usize), Executable>,
}

/// Search radius of the point tracker at its coarsest level. Region matching finds the long
/// moves of objects, so the tracker only needs to follow the rest locally, which keeps it cheap.
const TRACK_RADIUS: usize = 3;

/// One clip's motion request: the points to track (x0 positions) and the regions to match.
pub struct MotionJob<'c> {
    pub clip: &'c Clip,
    pub queries: Vec<[f32; 2]>,
    pub table: RegionTable,
}

/// What the GPU found for one [`MotionJob`]: tracks of its queries and the [`RegionMatch`]
/// summary [T, MAX_REGIONS, 3] of its regions.
pub struct Motion {
    pub tracks: Tracks,
    pub best: Vec<f32>,
}

impl<'a> GpuLabeller<'a> {
    pub fn new(gpu: &'a Gpu) -> Self {
        GpuLabeller {
            gpu,
            motion: HashMap::new(),
            segmenters: HashMap::new(),
        }
    }

    /// One graph for `b` clips of [t, 3, h, w] with `n` query points each: pyramid and point
    /// tracking, and region matching, per clip; one submit runs them all.
    fn motion_graph(&mut self, key: (usize, usize, usize, usize, usize)) -> Result<&Executable> {
        if !self.motion.contains_key(&key) {
            let (b, t, h, w, n) = key;
            let op = PatchTrack {
                radius: TRACK_RADIUS,
                ..PatchTrack::new(t, 3, h, w)
            };
            let mut g = Graph::new();
            for i in 0..b {
                let frames = g.input(&format!("frames{i}"), TensorDesc::f32([t, 3, h, w]));
                let points = g.input(&format!("points{i}"), TensorDesc::f32([n, 2]));
                let labels = g.input(&format!("labels{i}"), TensorDesc::f32([h, w]));
                let table = g.input(
                    &format!("table{i}"),
                    TensorDesc::f32([MAX_REGIONS, TABLE_COLS]),
                );
                let pyr = g.op("pyramid", Pyramid { levels: op.levels }, &[frames])?;
                let outs = g.op_multi("track", op, &[pyr, points])?;
                let best = g.op(
                    "match",
                    RegionMatch::for_size(h, w),
                    &[frames, labels, table],
                )?;
                g.output(&format!("tracks{i}"), outs[0]);
                g.output(&format!("vis{i}"), outs[1]);
                g.output(&format!("best{i}"), best);
            }
            self.motion.insert(key, g.compile(self.gpu)?);
        }
        Ok(&self.motion[&key])
    }

    fn segmenter(&mut self, b: usize, h: usize, w: usize) -> Result<&Executable> {
        if !self.segmenters.contains_key(&(b, h, w)) {
            let mut g = Graph::new();
            let x0 = g.input("x0", TensorDesc::f32([b, 3, h, w]));
            let op = Ccl {
                thresh: REGION_THRESH,
                skip_zero: false,
            };
            let regions = g.op("regions", op, &[x0])?;
            g.output("regions", regions);
            self.segmenters.insert((b, h, w), g.compile(self.gpu)?);
        }
        Ok(&self.segmenters[&(b, h, w)])
    }

    /// Tracks and matches every job in one submit. All clips must share one shape; each job's
    /// queries are padded to `capacity` so one graph serves clips tracking different counts.
    pub fn motions(&mut self, jobs: &[MotionJob], capacity: usize) -> Result<Vec<Motion>> {
        if jobs.is_empty() {
            return Ok(Vec::new());
        }
        let (t, h, w) = same_shape(jobs.iter().map(|j| j.clip))?;
        let longest = jobs.iter().map(|j| j.queries.len()).max().unwrap_or(0);
        let n = capacity.max(longest).max(1);
        let gpu = self.gpu;
        let exec = self.motion_graph((jobs.len(), t, h, w, n))?;
        for (i, job) in jobs.iter().enumerate() {
            let mut pts: Vec<f32> = job.queries.iter().flatten().copied().collect();
            pts.resize(2 * n, -1.0);
            exec.set_input(gpu, &format!("frames{i}"), &job.clip.planar())?;
            exec.set_input(gpu, &format!("points{i}"), &HostTensor::new([n, 2], pts)?)?;
            let labels = HostTensor::new([h, w], job.table.labels.clone())?;
            exec.set_input(gpu, &format!("labels{i}"), &labels)?;
            let table = HostTensor::new([MAX_REGIONS, TABLE_COLS], job.table.table.clone())?;
            exec.set_input(gpu, &format!("table{i}"), &table)?;
        }
        exec.run(gpu)?;
        jobs.iter()
            .enumerate()
            .map(|(i, job)| {
                let tr = exec.output(&format!("tracks{i}"))?.download(gpu)?;
                let vis = exec.output(&format!("vis{i}"))?.download(gpu)?;
                let mut tracks = Tracks::from_host(&tr, &vis);
                let q = job.queries.len();
                tracks.n = q;
                tracks.xy.truncate(q * t);
                tracks.vis.truncate(q * t);
                let best = exec.output(&format!("best{i}"))?.download(gpu)?.data;
                Ok(Motion { tracks, best })
            })
            .collect()
    }

    /// x0's colour regions of every clip as row-major labels (see [`Ccl`]), one submit.
    pub fn regions(&mut self, clips: &[&Clip]) -> Result<Vec<Vec<u32>>> {
        if clips.is_empty() {
            return Ok(Vec::new());
        }
        let (_, h, w) = same_shape(clips.iter().copied())?;
        let gpu = self.gpu;
        let exec = self.segmenter(clips.len(), h, w)?;
        let mut x0 = Vec::with_capacity(clips.len() * 3 * h * w);
        for c in clips {
            x0.extend(c.first_planar().data);
        }
        exec.set_input(gpu, "x0", &HostTensor::new([clips.len(), 3, h, w], x0)?)?;
        exec.run(gpu)?;
        let labels = exec.output("regions")?.download(gpu)?;
        Ok(labels
            .data
            .chunks_exact(h * w)
            .map(|img| img.iter().map(|&v| v as u32).collect())
            .collect())
    }
}

/// The one (T, H, W) of a batch of clips.
fn same_shape<'c>(mut clips: impl Iterator<Item = &'c Clip>) -> Result<(usize, usize, usize)> {
    let first = clips
        .next()
        .ok_or_else(|| Error::Invalid("an empty batch of clips".into()))?;
    let shape = (first.t, first.h, first.w);
    for c in clips {
        if (c.t, c.h, c.w) != shape {
            return Err(Error::Invalid(format!(
                "clips of one batch must share a shape: {shape:?} and {:?}",
                (c.t, c.h, c.w)
            )));
        }
    }
    Ok(shape)
}
