//! Point-tracking benchmarks: tracking a 60x60 grid through 7-frame clips at 64 and 256 px.

use super::{BenchCase, Prepared};
use crate::graph::Graph;
use crate::ops::flow::{pyramid_layout, PatchTrack, Pyramid};
use crate::ops::Op;
use crate::tensor::TensorDesc;

pub fn cases() -> Vec<BenchCase> {
    vec![case(64), case(256)]
}

fn case(size: usize) -> BenchCase {
    BenchCase {
        kernel: "patch_track",
        shape: format!("7x3x{size}x{size}, 3600 points, f32"),
        prepare: Box::new(move |gpu| {
            let op = PatchTrack::new(7, 3, size, size);
            let mut g = Graph::new();
            let frames = g.input("frames", TensorDesc::f32([7, 3, size, size]));
            let points = g.input("points", TensorDesc::f32([3600, 2]));
            let pyr = g.op("pyramid", Pyramid { levels: op.levels }, &[frames])?;
            let outs = g.op_multi("track", op, &[pyr, points])?;
            g.output("tracks", outs[0]);
            g.output("vis", outs[1]);
            let exec = g.compile(gpu)?;
            let (_, pyramid_len) = pyramid_layout(op.frames * op.channels, op.h, op.w, op.levels);
            let ins = [TensorDesc::f32([pyramid_len]), TensorDesc::f32([3600, 2])];
            let outs = op.infer(&ins)?;
            Ok(Prepared::new(exec, op.cost(&ins, &outs)))
        }),
        baseline: None,
        baseline_name: None,
    }
}
