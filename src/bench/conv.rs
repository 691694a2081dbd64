//! Conv benchmarks: the default UNets' stride-1 3x3 layers (each by the adapter's tile table,
//! forced direct and forced Winograd), the SD-VAE stride-2 downsample and the temporal conv, each
//! against im2col + a CPU sgemm of the same work in the same run.

use super::baseline::sgemm;
use super::{median, BenchCase, Prepared};
use crate::graph::Graph;
use crate::ops::conv::{Conv2d, ConvTile, Padding, TemporalConv1d, WeightLayout};
use crate::ops::Op;
use crate::tensor::{DType, HostTensor, Tensor, TensorDesc};

pub fn cases() -> Vec<BenchCase> {
    // Each stride-1 3x3 layer three times: by the adapter's tile table, and forced onto the
    // direct subgroup kernel and onto Winograd, so the table's choice is measured in one run.
    let conv3 = |n: usize, c: usize, hw: usize, tile: Option<ConvTile>| {
        let mut op = Conv2d::new(1, Padding::Pad(1));
        op.bias = true;
        op.weight = WeightLayout::Packed { cout: c };
        op.tile = tile;
        let how = match tile {
            None => "",
            Some(ConvTile::Winograd) => " winograd",
            Some(_) => " direct",
        };
        case(
            format!("3x3 s1 p1 [{n}, {c}, {hw}, {hw}] -> {c} packed+bias f32{how}"),
            op,
            vec![
                TensorDesc::f32([n, c, hw, hw]),
                TensorDesc::f32([c, 3, 3, c.div_ceil(4) * 4]),
                TensorDesc::f32([c]),
            ],
            Im2col::square(n, c, hw, c, 3, 1, 1, hw),
        )
    };
    let down = {
        let mut op = Conv2d::new(2, Padding::DownAsym);
        op.bias = true;
        op.weight = WeightLayout::Packed { cout: 128 };
        case(
            "3x3 s2 asym-pad [1, 128, 64, 64] -> 128 packed+bias f32".into(),
            op,
            vec![
                TensorDesc::f32([1, 128, 64, 64]),
                TensorDesc::f32([128, 3, 3, 128]),
                TensorDesc::f32([128]),
            ],
            // Padding on the right and bottom only: no shift of the window's origin.
            Im2col::square(1, 128, 64, 128, 3, 2, 0, 32),
        )
    };
    let temporal = case(
        "temporal k3 [1, 6, 128, 32, 32] -> 128 +bias f32".into(),
        TemporalConv1d {
            weight: WeightLayout::Packed { cout: 128 },
            ..TemporalConv1d::new(true)
        },
        vec![
            TensorDesc::f32([1, 6, 128, 32, 32]),
            TensorDesc::f32([128, 3, 1, 128]),
            TensorDesc::f32([128]),
        ],
        Im2col::frames(128, 6, 32 * 32, 128),
    );
    // The default UNets' layers: psi (one 16x16 frame, 64 and 128 channels) and phi (six frames).
    let layers = [
        (1, 32, 64),
        (1, 64, 16),
        (6, 64, 16),
        (6, 32, 16),
        (6, 64, 8),
        (6, 128, 16),
        (6, 128, 64),
        (1, 128, 8),
        (1, 128, 4),
    ];
    let mut cases: Vec<BenchCase> = layers
        .iter()
        .flat_map(|&(n, c, hw)| {
            [
                conv3(n, c, hw, None),
                conv3(n, c, hw, Some(ConvTile::Subgroup8)),
                conv3(n, c, hw, Some(ConvTile::Winograd)),
            ]
        })
        .collect();
    cases.extend([down, temporal]);
    // phi's temporal layers (six frames, 16x16 / 8x8 / 4x4 latents), each on the frame GEMM and
    // on conv2d's subgroup kernel, so the choice is measured in one run.
    for (c, side) in [(32, 16), (64, 16), (64, 8), (64, 4)] {
        for frame_gemm in [true, false] {
            let op = TemporalConv1d {
                weight: WeightLayout::Packed { cout: c },
                frame_gemm,
                ..TemporalConv1d::new(true)
            };
            let how = if frame_gemm { "" } else { " direct" };
            cases.push(case(
                format!("temporal k3 [1, 6, {c}, {side}, {side}] -> {c} +bias f32{how}"),
                op,
                vec![
                    TensorDesc::f32([1, 6, c, side, side]),
                    TensorDesc::f32([c, 3, 1, c.div_ceil(4) * 4]),
                    TensorDesc::f32([c]),
                ],
                Im2col::frames(c, 6, side * side, c),
            ));
        }
    }
    cases
}

fn case(
    shape: String,
    op: impl Op + Clone + 'static,
    descs: Vec<TensorDesc>,
    base: Im2col,
) -> BenchCase {
    BenchCase {
        kernel: "conv",
        shape,
        prepare: Box::new(move |gpu| {
            let mut g = Graph::new();
            let mut ids = Vec::new();
            for (i, d) in descs.iter().enumerate() {
                let h = HostTensor::random(d.shape.clone(), i as u64 + 1, 0.5);
                ids.push(g.constant(&format!("in{i}"), Tensor::upload(gpu, &h, DType::F32)?));
            }
            let y = g.op("conv", op.clone(), &ids)?;
            g.output("y", y);
            let exec = g.compile(gpu)?;
            let outs = op.infer(&descs)?;
            Ok(Prepared::new(exec, op.cost(&descs, &outs)))
        }),
        baseline: Some(Box::new(move || im2col_gemm_gflops(&base))),
        baseline_name: Some(IM2COL_BASELINE),
    }
}

/// What the conv benchmarks compare with in the same run: im2col into a [pixels, C*kh*kw]
/// matrix, then one sgemm with the [C*kh*kw, Cout] weights (the BLAS route to a conv).
const IM2COL_BASELINE: &str = if cfg!(feature = "blas") {
    "im2col+openblas"
} else {
    "im2col+matrixmultiply"
};

/// One conv's geometry for the CPU baseline (NCHW input, zero padding).
#[derive(Debug, Clone, Copy)]
struct Im2col {
    n: usize,
    c: usize,
    h: usize,
    w: usize,
    kh: usize,
    kw: usize,
    stride: usize,
    pad_t: usize,
    pad_l: usize,
    ho: usize,
    wo: usize,
    cout: usize,
}

impl Im2col {
    /// A square image and kernel with the same padding on the top and left.
    #[allow(clippy::too_many_arguments)]
    fn square(
        n: usize,
        c: usize,
        hw: usize,
        cout: usize,
        k: usize,
        stride: usize,
        pad: usize,
        out: usize,
    ) -> Self {
        Im2col {
            n,
            c,
            h: hw,
            w: hw,
            kh: k,
            kw: k,
            stride,
            pad_t: pad,
            pad_l: pad,
            ho: out,
            wo: out,
            cout,
        }
    }

    /// A k3 temporal conv over `frames` frames of `pixels` pixels as the (3 x 1) window over
    /// [C, frames, pixels]: M = frames * pixels, K = 3 C.
    fn frames(c: usize, frames: usize, pixels: usize, cout: usize) -> Self {
        Im2col {
            n: 1,
            c,
            h: frames,
            w: pixels,
            kh: 3,
            kw: 1,
            stride: 1,
            pad_t: 1,
            pad_l: 0,
            ho: frames,
            wo: pixels,
            cout,
        }
    }

    fn k_dim(&self) -> usize {
        self.c * self.kh * self.kw
    }

    fn pixels(&self) -> usize {
        self.n * self.ho * self.wo
    }

    /// Row (image, oy, ox) of `cols` holds the window's taps in (channel, ky, kx) order.
    fn fill(&self, x: &[f32], cols: &mut [f32]) {
        let kd = self.k_dim();
        for (row, out) in cols.chunks_exact_mut(kd).enumerate() {
            let img = row / (self.ho * self.wo);
            let (oy, ox) = ((row / self.wo) % self.ho, row % self.wo);
            let mut j = 0;
            for ci in 0..self.c {
                let plane = &x[(img * self.c + ci) * self.h * self.w..][..self.h * self.w];
                for ky in 0..self.kh {
                    let iy = (oy * self.stride + ky).checked_sub(self.pad_t);
                    for kx in 0..self.kw {
                        let ix = (ox * self.stride + kx).checked_sub(self.pad_l);
                        out[j] = match (iy, ix) {
                            (Some(iy), Some(ix)) if iy < self.h && ix < self.w => {
                                plane[iy * self.w + ix]
                            }
                            _ => 0.0,
                        };
                        j += 1;
                    }
                }
            }
        }
    }
}

/// GFLOP/s of the im2col + sgemm route for `g` (median of five runs, im2col included).
fn im2col_gemm_gflops(g: &Im2col) -> f64 {
    let (m, kd, n) = (g.pixels(), g.k_dim(), g.cout);
    let x = HostTensor::random([g.n, g.c, g.h, g.w], 1, 1.0).data;
    let w = HostTensor::random([kd, n], 2, 1.0).data;
    let mut cols = vec![0.0f32; m * kd];
    let mut y = vec![0.0f32; m * n];
    let mut times: Vec<f64> = (0..5)
        .map(|_| {
            let t = std::time::Instant::now();
            g.fill(&x, &mut cols);
            sgemm(m, n, kd, &cols, &w, false, &mut y);
            t.elapsed().as_secs_f64()
        })
        .collect();
    std::hint::black_box(&y);
    2.0 * (m * kd * n) as f64 / median(&mut times) / 1e9
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The baseline times real conv work: im2col + sgemm equals the conv's CPU reference.
    #[test]
    fn im2col_baseline_computes_the_conv() {
        let g = Im2col::square(2, 3, 7, 5, 3, 2, 1, 4);
        let x = HostTensor::random([2, 3, 7, 7], 3, 1.0);
        let w = HostTensor::random([5, 3, 3, 3], 4, 1.0);
        let want = Conv2d::new(2, Padding::Pad(1)).cpu(&[&x, &w]).unwrap();
        assert_eq!(want[0].shape, [2, 5, 4, 4]);
        let kd = g.k_dim();
        let mut wt = vec![0.0f32; kd * 5];
        for co in 0..5 {
            for k in 0..kd {
                wt[k * 5 + co] = w.data[co * kd + k];
            }
        }
        let mut cols = vec![0.0f32; g.pixels() * kd];
        g.fill(&x.data, &mut cols);
        let mut y = vec![0.0f32; g.pixels() * 5];
        sgemm(g.pixels(), 5, kd, &cols, &wt, false, &mut y);
        for img in 0..2 {
            for co in 0..5 {
                for p in 0..16 {
                    let got = y[(img * 16 + p) * 5 + co];
                    let exp = want[0].data[(img * 5 + co) * 16 + p];
                    assert!(
                        (got - exp).abs() < 1e-4,
                        "img {img} co {co} px {p}: {got} vs {exp}"
                    );
                }
            }
        }
    }
}
