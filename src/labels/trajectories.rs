//! Point trajectories through a clip: what the GPU tracker and the importers produce, and what
//! region motion and selection work on.

use crate::error::{Error, Result};
use crate::tensor::HostTensor;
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
            xy: points
                .iter()
                .flat_map(|&p| std::iter::repeat_n(p, t))
                .collect(),
            vis: vec![true; points.len() * t],
        }
    }

    /// Copies point `j` of `from` into point `i`.
    pub fn set_point(&mut self, i: usize, from: &Tracks, j: usize) {
        let t = self.t;
        self.xy[i * t..(i + 1) * t].copy_from_slice(&from.xy[j * t..(j + 1) * t]);
        self.vis[i * t..(i + 1) * t].copy_from_slice(&from.vis[j * t..(j + 1) * t]);
    }

    /// From the tracker's outputs: positions [N, T, 2] and visibility [N, T], point-major.
    pub(super) fn from_host(tr: &HostTensor, vis: &HostTensor) -> Tracks {
        let (n, t) = (vis.shape[0], vis.shape[1]);
        Tracks {
            n,
            t,
            xy: tr.data.chunks_exact(2).map(|c| [c[0], c[1]]).collect(),
            vis: vis.data.iter().map(|&v| v > 0.5).collect(),
        }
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
