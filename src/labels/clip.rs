//! A clip to label: RGB8 frames [T, H, W, 3], checked, and the views the kernels need.

use crate::error::{Error, Result};
use crate::sim::dataset::Episode;
use crate::tensor::HostTensor;
use std::path::Path;

#[derive(Debug, Clone)]
pub struct Clip {
    pub frames: Vec<u8>,
    pub t: usize,
    pub h: usize,
    pub w: usize,
}

impl Clip {
    /// Checks that there are at least two frames of one size; errors name `path`.
    pub fn new(path: &Path, frames: Vec<u8>, t: usize, h: usize, w: usize) -> Result<Clip> {
        if t < 2 {
            return Err(Error::file(
                path,
                format!("a clip needs at least 2 frames to show motion, found {t}"),
            ));
        }
        if h == 0 || w == 0 || frames.len() != t * h * w * 3 {
            return Err(Error::file(
                path,
                format!(
                    "frames of mismatched sizes: {} bytes is not {t} frames of {h}x{w}x3",
                    frames.len()
                ),
            ));
        }
        Ok(Clip { frames, t, h, w })
    }

    pub fn from_episode(path: &Path, ep: &Episode) -> Result<Clip> {
        let s = ep.meta.size;
        let t = if s == 0 {
            0
        } else {
            ep.frames.len() / (s * s * 3)
        };
        Clip::new(path, ep.frames.clone(), t, s, s)
    }

    /// Frame k as an RGB8 slice.
    pub fn frame(&self, k: usize) -> &[u8] {
        let n = self.h * self.w * 3;
        &self.frames[k * n..(k + 1) * n]
    }

    /// Frames as f32 [T, 3, H, W] in [0, 1] (the kernels' planar layout).
    pub fn planar(&self) -> HostTensor {
        let (h, w) = (self.h, self.w);
        let mut data = vec![0.0f32; self.t * 3 * h * w];
        for f in 0..self.t {
            let src = self.frame(f);
            for i in 0..h * w {
                for c in 0..3 {
                    data[(f * 3 + c) * h * w + i] = src[3 * i + c] as f32 / 255.0;
                }
            }
        }
        HostTensor {
            shape: vec![self.t, 3, h, w],
            data,
        }
    }

    /// x0 as f32 [1, 3, H, W].
    pub fn first_planar(&self) -> HostTensor {
        let all = self.planar();
        HostTensor {
            shape: vec![1, 3, self.h, self.w],
            data: all.data[..3 * self.h * self.w].to_vec(),
        }
    }

    /// Colour of x0 at pixel index i, as f32 RGB in [0, 255].
    pub fn x0_rgb(&self, i: usize) -> [f32; 3] {
        let f = self.frame(0);
        [f[3 * i] as f32, f[3 * i + 1] as f32, f[3 * i + 2] as f32]
    }
}

/// An M x M grid of query points on pixel centres, evenly spread with a half-cell margin
/// (Co-Tracker's grid convention), as (x, y) pixel-index coordinates.
pub fn grid_points(m: usize, h: usize, w: usize) -> Vec<[f32; 2]> {
    let m = m.max(1);
    let at = |k: usize, size: usize| {
        let v = (k as f32 + 0.5) * size as f32 / m as f32 - 0.5;
        v.round().clamp(0.0, (size - 1) as f32)
    };
    let mut pts = Vec::with_capacity(m * m);
    for j in 0..m {
        for i in 0..m {
            pts.push([at(i, w), at(j, h)]);
        }
    }
    pts
}
