//! Winograd F(4x4, 3x3) for stride-1 3x3 [`Conv2d`]s (shaders/winograd.wgsl).
//!
//! Each 4x4 output tile is `A^T [sum_c (G g_c G^T) * (B^T d_c B)] A` with `d_c` the 6x6 input
//! window of channel c and `g_c` its 3x3 kernel: the weight transform U = G g G^T (a setup
//! dispatch into a persistent buffer, so it runs once where the weight is a graph constant),
//! the input transform V = B^T d B, 36 GEMMs M[xi] = U[xi] V[xi] ([Cout, Cin] x [Cin, tiles],
//! the matmul op's kernel) and the output transform with the conv's epilogue. 36 multiplies
//! per 16 outputs and input channel instead of 144.
//!
//! Error: f32 throughout (scratch included). On 128 channels of unit inputs and 0.05 weights a
//! tile's outputs differ from a f64 direct conv by about 8e-6 at outputs of up to 2, against
//! 4e-7 for a f32 direct conv: the transforms' coefficients (up to 5 in, 8 out) scale the
//! rounding. With f16 scratch it would be 1.9e-2, against 1.0e-3 for a direct conv on f16
//! inputs, which is why U, V and M stay f32 on every adapter.
//!
//! Large convs run in chunks of tiles so that V and M stay within [`CHUNK_BYTES`]; the input
//! and output transforms address tiles by their flat index, so a chunk may start anywhere.

use bytemuck::Zeroable;

use super::{Conv2d, Geom, WeightLayout};
use crate::error::Result;
use crate::gpu::BindingKind::{ReadOnly, ReadWrite};
use crate::gpu::Gpu;
use crate::ops::contract::{uniform_struct, Kernel, KernelContract};
use crate::ops::matmul::{subgroup_rows, Matmul};
use crate::ops::{grid, Bind, Dispatch, KernelPlan, Op, Slot};
use crate::tensor::{HostTensor, TensorDesc};

const SHADER: &str = "winograd";
/// wt, U.
const WEIGHT: Kernel<Params> = Kernel::new(SHADER, "wino_weight", &[ReadOnly, ReadWrite]);
/// x, x2 (x again without a concat), V.
const INPUT: Kernel<Params> = Kernel::new(SHADER, "wino_input", &[ReadOnly, ReadOnly, ReadWrite]);
/// M, bias, residual (absent ones bound to M), y.
const OUTPUT: Kernel<Params> = Kernel::new(
    SHADER,
    "wino_output",
    &[ReadOnly, ReadOnly, ReadOnly, ReadWrite],
);

pub const KERNELS: &[KernelContract] = &[WEIGHT.contract(), INPUT.contract(), OUTPUT.contract()];

/// Output pixels per tile side, and the input window's side.
pub const TILE: usize = 4;
const WINDOW: usize = TILE + 2;
/// Element-wise products per tile: one GEMM each.
const POSITIONS: usize = WINDOW * WINDOW;
/// Most bytes of V (and of M) per chunk of tiles.
pub const CHUNK_BYTES: u64 = 32 << 20;
const WG: u32 = 64;

/// Where the plan keeps U (persistent: the weight transform runs once where the weight is a
/// graph constant), V and M (scratch).
const U: Slot = Slot::Persistent(0);
const V: Slot = Slot::Scratch(0);
const M: Slot = Slot::Scratch(1);

fn bind(slot: Slot) -> Bind {
    Bind { slot, range: None }
}

uniform_struct! {
    struct Params {
        c1: u32,
        c2: u32,
        cin: u32,
        h: u32,
        w: u32,
        cout: u32,
        cout4: u32,
        ho: u32,
        wo: u32,
        pad_t: u32,
        pad_l: u32,
        tiles_x: u32,
        tiles_y: u32,
        tiles: u32,
        t0: u32,
        nt: u32,
        ld: u32,
        alpha: f32,
        beta: f32,
        bias_frames: u32,
        epilogue: u32,
        _pad0: u32,
        _pad1: u32,
        _pad2: u32,
    }
}

/// How a conv fits this path.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) enum Fit {
    /// Not a stride-1 3x3 conv over a multiple of 4 input channels (the GEMM's vec4 loads).
    Cannot,
    /// It runs, but the direct kernel is as fast or faster.
    Can,
    /// Faster than the direct kernel on CPU Vulkan: at least [`MIN_TILES`] tiles per image and
    /// [`MIN_CHANNELS`] channels in and out.
    Pays,
}

/// Tiles per image below which the direct kernel runs. Per image, not per batch, so that an
/// image's result never depends on how many others share its batch (a frame decoded alone and
/// in a clip must round the same way). Fewer tiles leave most of the GEMM kernel's blocks
/// empty: psi's 8x8 and 4x4 layers (4 and 1 tiles) ran 1.3-5x slower than direct; psi's 16x16
/// layers (16 tiles) 1.1-1.2x faster (`bench --kernel conv`).
const MIN_TILES: usize = 16;
/// With few channels the transforms, not the GEMMs, take the time.
const MIN_CHANNELS: usize = 16;

pub(super) fn fit(conv: &Conv2d, g: &Geom) -> Fit {
    let cin = g.c1 + g.c2;
    if g.k != 3 || conv.stride != 1 || !cin.is_multiple_of(4) {
        return Fit::Cannot;
    }
    let tiles = g.ho.div_ceil(TILE) * g.wo.div_ceil(TILE);
    if tiles >= MIN_TILES && cin.min(g.cout) >= MIN_CHANNELS {
        Fit::Pays
    } else {
        Fit::Can
    }
}

/// Tiles per chunk: as many as keep V and M within `budget` bytes, a multiple of 4, at least 4.
fn chunk_tiles(g: &Geom, budget: u64) -> usize {
    let per_tile = (POSITIONS * 4 * (g.c1 + g.c2).max(g.cout)) as u64;
    ((budget / per_tile) as usize / 4 * 4).max(4)
}

/// The plan, or `None` where a tensor it binds whole is over the binding limit (the direct
/// kernels split those by images).
pub(super) fn plan(
    conv: &Conv2d,
    gpu: &Gpu,
    g: &Geom,
    inputs: &[TensorDesc],
    outputs: &[TensorDesc],
    limit: u64,
) -> Result<Option<KernelPlan>> {
    let cin = g.c1 + g.c2;
    let u_bytes = (POSITIONS * g.cout * cin * 4) as u64;
    let whole = inputs.iter().chain(outputs).map(TensorDesc::bytes);
    if u_bytes > limit || whole.max().unwrap_or(0) > limit {
        return Ok(None);
    }
    let (tiles_y, tiles_x) = (g.ho.div_ceil(TILE), g.wo.div_ceil(TILE));
    let tiles = g.n * tiles_y * tiles_x;
    let per_chunk = chunk_tiles(g, CHUNK_BYTES.min(limit)).min(tiles.div_ceil(4) * 4);
    let ld_max = per_chunk.min(tiles).div_ceil(4) * 4;
    let (alpha, beta) = match conv.act {
        super::UnaryKind::Affine { alpha, beta } => (alpha, beta),
        _ => (1.0, 0.0),
    };
    let base = Params {
        c1: g.c1 as u32,
        c2: g.c2 as u32,
        cin: cin as u32,
        h: g.h as u32,
        w: g.w as u32,
        cout: g.cout as u32,
        cout4: g.cout.div_ceil(4) as u32,
        ho: g.ho as u32,
        wo: g.wo as u32,
        pad_t: g.pad_t as u32,
        pad_l: g.pad_l as u32,
        tiles_x: tiles_x as u32,
        tiles_y: tiles_y as u32,
        tiles: tiles as u32,
        alpha,
        beta,
        bias_frames: conv.bias_frames as u32,
        epilogue: super::epilogue_bits(conv.act.code(), conv.bias, conv.residual),
        ..Zeroable::zeroed()
    };
    let dtype = outputs[0].dtype;
    let packed = matches!(conv.weight, WeightLayout::Packed { .. }) as u8 as f64;
    // By one image's tiles, like `fit`: the batch never changes how an image is computed.
    let rows = tiles_as_rows(g.cout, tiles_y * tiles_x);
    let slots = conv.input_slots();
    let setup = vec![WEIGHT
        .dispatch(dtype, &base)
        .constant("WG", WG as f64)
        .constant("PACKED", packed)
        .constant("TILES_AS_ROWS", rows as u8 as f64)
        .workgroups(grid(gpu, ((g.cout * cin) as u64).div_ceil(WG as u64)))
        .label("weight")
        .bind(Bind::input(slots.weight))
        .bind(bind(U))];
    let mut dispatches = Vec::new();
    let x2 = Bind::input(slots.x2.unwrap_or(slots.x));
    let bias = slots.bias.map_or(bind(M), Bind::input);
    let res = slots.residual.map_or(bind(M), Bind::input);
    for t0 in (0..tiles).step_by(per_chunk) {
        let nt = per_chunk.min(tiles - t0);
        let ld = nt.div_ceil(4) * 4;
        let p = Params {
            t0: t0 as u32,
            nt: nt as u32,
            ld: ld as u32,
            ..base
        };
        dispatches.push(
            INPUT
                .dispatch(dtype, &p)
                .constant("WG", WG as f64)
                .constant("HAS_X2", conv.concat as u8 as f64)
                .workgroups(grid(gpu, ((cin * ld) as u64).div_ceil(WG as u64)))
                .label("input")
                .bind(Bind::input(slots.x))
                .bind(x2.clone())
                .bind(bind(V)),
        );
        dispatches.push(gemm(gpu, g, ld, rows)?);
        dispatches.push(
            OUTPUT
                .dispatch(dtype, &p)
                .constant("WG", WG as f64)
                .constant("TILES_AS_ROWS", rows as u8 as f64)
                .workgroups(grid(gpu, ((g.cout * nt) as u64).div_ceil(WG as u64)))
                .label("output")
                .bind(bind(M))
                .bind(bias.clone())
                .bind(res.clone())
                .bind(Bind::output(0)),
        );
    }
    Ok(Some(KernelPlan {
        scratch: vec![
            (POSITIONS * cin * ld_max * 4) as u64,
            (POSITIONS * g.cout * ld_max * 4) as u64,
        ],
        persistent: vec![u_bytes],
        setup,
        dispatches,
    }))
}

/// Whether the GEMMs run as V^T U^T, tiles x Cout (TILES_AS_ROWS in the shader), rather than
/// U V, Cout x tiles: whichever leaves fewer cells of the lavapipe matmul kernel's blocks (32 or
/// 64 rows, as `subgroup_rows` picks, x 64 columns) empty for `ld` tiles. V^T U^T needs Cout a
/// multiple of 4 (the kernel's vec4 loads of U).
fn tiles_as_rows(cout: usize, ld: usize) -> bool {
    let cells = |rows: usize, cols: usize| {
        let block = subgroup_rows(rows);
        rows.div_ceil(block) * block * cols.div_ceil(64) * 64
    };
    cout.is_multiple_of(4) && cells(ld, cout) < cells(cout, ld)
}

/// The 36 GEMMs of one chunk of `ld` tile columns: the matmul op's own dispatch for
/// [36, Cout, Cin] x [36, Cin, ld] (or, tiles as rows, [36, Cin, ld]^T x [36, Cin, Cout]),
/// bound to the scratch buffers.
fn gemm(gpu: &Gpu, g: &Geom, ld: usize, rows: bool) -> Result<Dispatch> {
    let cin = g.c1 + g.c2;
    let (mm, a, b, c, slots) = if rows {
        let mm = Matmul {
            trans_a: true,
            ..Matmul::default()
        };
        let a = TensorDesc::f32([POSITIONS, cin, ld]);
        let b = TensorDesc::f32([POSITIONS, cin, g.cout]);
        (mm, a, b, TensorDesc::f32([POSITIONS, ld, g.cout]), [V, U])
    } else {
        let a = TensorDesc::f32([POSITIONS, g.cout, cin]);
        let b = TensorDesc::f32([POSITIONS, cin, ld]);
        let c = TensorDesc::f32([POSITIONS, g.cout, ld]);
        (Matmul::default(), a, b, c, [U, V])
    };
    let mut d = mm
        .plan(gpu, &[a, b], &[c])?
        .dispatches
        .pop()
        .expect("matmul plans one dispatch");
    let mm_slots = mm.input_slots();
    for b in &mut d.bindings {
        b.slot = match b.slot {
            Slot::Input(i) if i == mm_slots.b => slots[1],
            Slot::Output(0) => M,
            _ => slots[0],
        };
    }
    Ok(d.label("gemm"))
}

/// B^T, G and A^T for the points 0, 1, -1, 2, -2 and infinity (Lavin & Gray).
const BT: [[f32; WINDOW]; WINDOW] = [
    [4.0, 0.0, -5.0, 0.0, 1.0, 0.0],
    [0.0, -4.0, -4.0, 1.0, 1.0, 0.0],
    [0.0, 4.0, -4.0, -1.0, 1.0, 0.0],
    [0.0, -2.0, -1.0, 2.0, 1.0, 0.0],
    [0.0, 2.0, -1.0, -2.0, 1.0, 0.0],
    [0.0, 4.0, 0.0, -5.0, 0.0, 1.0],
];
const G: [[f32; 3]; WINDOW] = [
    [0.25, 0.0, 0.0],
    [-1.0 / 6.0, -1.0 / 6.0, -1.0 / 6.0],
    [-1.0 / 6.0, 1.0 / 6.0, -1.0 / 6.0],
    [1.0 / 24.0, 1.0 / 12.0, 1.0 / 6.0],
    [1.0 / 24.0, -1.0 / 12.0, 1.0 / 6.0],
    [0.0, 0.0, 1.0],
];
const AT: [[f32; WINDOW]; TILE] = [
    [1.0, 1.0, 1.0, 1.0, 1.0, 0.0],
    [0.0, 1.0, -1.0, 2.0, -2.0, 0.0],
    [0.0, 1.0, 1.0, 4.0, 4.0, 0.0],
    [0.0, 1.0, -1.0, 8.0, -8.0, 1.0],
];

/// `l` [R, K] x `r` [K, C] for small fixed matrices.
fn mul<const R: usize, const K: usize, const C: usize>(
    l: &[[f32; K]; R],
    r: &[[f32; C]; K],
) -> [[f32; C]; R] {
    let mut out = [[0.0; C]; R];
    for (i, row) in out.iter_mut().enumerate() {
        for (j, o) in row.iter_mut().enumerate() {
            *o = (0..K).map(|k| l[i][k] * r[k][j]).sum();
        }
    }
    out
}

fn transpose<const R: usize, const C: usize>(m: &[[f32; C]; R]) -> [[f32; R]; C] {
    let mut out = [[0.0; R]; C];
    for (i, row) in m.iter().enumerate() {
        for (j, &v) in row.iter().enumerate() {
            out[j][i] = v;
        }
    }
    out
}

/// The plain CPU reference of the Winograd path: the same algorithm in f32, for a conv with
/// `x` [N, Cin, H, W], `w` [Cout, Cin, 3, 3] (PyTorch layout) and `pad` zeros on every side.
/// No bias or epilogue. Its error against a direct conv is the error the kernels can have.
pub fn reference(x: &HostTensor, w: &HostTensor, pad: usize) -> HostTensor {
    let [n, cin, h, wd] = x.shape[..] else {
        panic!("x must be [N, C, H, W], found {:?}", x.shape)
    };
    let cout = w.shape[0];
    assert_eq!(w.shape, [cout, cin, 3, 3], "weight shape");
    let (ho, wo) = (h + 2 * pad - 2, wd + 2 * pad - 2);
    let u: Vec<[[f32; WINDOW]; WINDOW]> = (0..cout * cin)
        .map(|i| {
            let mut g = [[0.0; 3]; 3];
            for (t, &v) in w.data[i * 9..][..9].iter().enumerate() {
                g[t / 3][t % 3] = v;
            }
            mul(&mul(&G, &g), &transpose(&G))
        })
        .collect();
    let mut y = HostTensor::zeros([n, cout, ho, wo]);
    for img in 0..n {
        for ty in 0..ho.div_ceil(TILE) {
            for tx in 0..wo.div_ceil(TILE) {
                let v: Vec<[[f32; WINDOW]; WINDOW]> = (0..cin)
                    .map(|c| {
                        let mut d = [[0.0; WINDOW]; WINDOW];
                        for (r, row) in d.iter_mut().enumerate() {
                            for (s, e) in row.iter_mut().enumerate() {
                                let iy = (ty * TILE + r) as isize - pad as isize;
                                let ix = (tx * TILE + s) as isize - pad as isize;
                                if (0..h as isize).contains(&iy) && (0..wd as isize).contains(&ix) {
                                    *e = x.data
                                        [((img * cin + c) * h + iy as usize) * wd + ix as usize];
                                }
                            }
                        }
                        mul(&mul(&BT, &d), &transpose(&BT))
                    })
                    .collect();
                for co in 0..cout {
                    let mut m = [[0.0f32; WINDOW]; WINDOW];
                    for (c, vc) in v.iter().enumerate() {
                        let uc = &u[co * cin + c];
                        for (i, row) in m.iter_mut().enumerate() {
                            for (j, e) in row.iter_mut().enumerate() {
                                *e += uc[i][j] * vc[i][j];
                            }
                        }
                    }
                    let out = mul(&mul(&AT, &m), &transpose(&AT));
                    for (r, row) in out.iter().enumerate() {
                        for (s, &val) in row.iter().enumerate() {
                            let (oy, ox) = (ty * TILE + r, tx * TILE + s);
                            if oy < ho && ox < wo {
                                y.data[((img * cout + co) * ho + oy) * wo + ox] = val;
                            }
                        }
                    }
                }
            }
        }
    }
    y
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Direct conv in f64: the exact answer the f32 paths are measured against.
    fn direct_f64(x: &HostTensor, w: &HostTensor, pad: usize) -> Vec<f64> {
        let [n, cin, h, wd] = x.shape[..] else {
            unreachable!()
        };
        let cout = w.shape[0];
        let (ho, wo) = (h + 2 * pad - 2, wd + 2 * pad - 2);
        let mut y = vec![0.0; n * cout * ho * wo];
        for img in 0..n {
            for co in 0..cout {
                for oy in 0..ho {
                    for ox in 0..wo {
                        let mut acc = 0.0f64;
                        for c in 0..cin {
                            for t in 0..9 {
                                let iy = (oy + t / 3) as isize - pad as isize;
                                let ix = (ox + t % 3) as isize - pad as isize;
                                if (0..h as isize).contains(&iy) && (0..wd as isize).contains(&ix) {
                                    let xv = x.data
                                        [((img * cin + c) * h + iy as usize) * wd + ix as usize];
                                    acc += xv as f64 * w.data[(co * cin + c) * 9 + t] as f64;
                                }
                            }
                        }
                        y[((img * cout + co) * ho + oy) * wo + ox] = acc;
                    }
                }
            }
        }
        y
    }

    #[test]
    fn transforms_compute_a_3_tap_correlation_exactly() {
        // A^T [(G g) . (B^T d)] for one dimension equals the 4 outputs of a 3-tap window.
        let d = [0.3f32, -1.2, 0.7, 2.0, -0.4, 1.1];
        let g = [0.5f32, -0.25, 1.5];
        let gg: Vec<f32> = G
            .iter()
            .map(|r| (0..3).map(|k| r[k] * g[k]).sum())
            .collect();
        let bd: Vec<f32> = BT
            .iter()
            .map(|r| (0..6).map(|k| r[k] * d[k]).sum())
            .collect();
        for (i, row) in AT.iter().enumerate() {
            let got: f32 = (0..6).map(|k| row[k] * gg[k] * bd[k]).sum();
            let want: f32 = (0..3).map(|k| d[i + k] * g[k]).sum();
            assert!((got - want).abs() < 1e-5, "output {i}: {got} vs {want}");
        }
    }

    #[test]
    fn reference_matches_a_direct_conv_on_odd_shapes_within_its_error() {
        for (n, cin, cout, h, w, pad, seed) in [
            (1, 4, 5, 7, 9, 1, 1),
            (2, 3, 2, 4, 4, 1, 2),
            (1, 8, 3, 6, 5, 0, 3),
            (1, 128, 4, 8, 8, 1, 4),
        ] {
            let x = HostTensor::random([n, cin, h, w], seed, 1.0);
            let wt = HostTensor::random([cout, cin, 3, 3], seed + 10, 0.05);
            let got = reference(&x, &wt, pad);
            let want = direct_f64(&x, &wt, pad);
            let scale = want.iter().fold(0.0f64, |a, v| a.max(v.abs()));
            let err = got
                .data
                .iter()
                .zip(&want)
                .fold(0.0f64, |a, (&g, &e)| a.max((g as f64 - e).abs()));
            // Measured 8e-6 at scale 2 for 128 channels; a wrong matrix entry gives O(scale).
            assert!(
                err <= 1e-5 * scale.max(1.0),
                "[{n}, {cin}, {h}, {w}] -> {cout} pad {pad}: max error {err:e} at scale {scale}"
            );
        }
    }

    #[test]
    fn gemms_take_the_orientation_that_fills_more_of_the_kernel_blocks() {
        // Few tiles and a 64-multiple Cout: tiles as rows (psi's and phi's deep layers).
        assert!(tiles_as_rows(128, 4));
        assert!(tiles_as_rows(40, 24));
        // Many tiles over 32 channels: Cout as rows.
        assert!(!tiles_as_rows(32, 1024));
        assert!(!tiles_as_rows(32, 96));
        // Cout not a multiple of 4 cannot be the GEMM's vec4-loaded columns.
        assert!(!tiles_as_rows(33, 4));
    }

    #[test]
    fn chunks_keep_v_and_m_within_the_budget() {
        let g = Geom {
            n: 7,
            c1: 128,
            c2: 0,
            h: 256,
            w: 256,
            cout: 128,
            k: 3,
            ho: 256,
            wo: 256,
            pad_t: 1,
            pad_l: 1,
        };
        let t = chunk_tiles(&g, CHUNK_BYTES);
        assert_eq!(t % 4, 0);
        assert!((POSITIONS * 4 * 128 * t) as u64 <= CHUNK_BYTES);
        assert!((POSITIONS * 4 * 128 * (t + 4)) as u64 > CHUNK_BYTES);
        assert_eq!(chunk_tiles(&g, 1), 4, "at least one vec4 of tiles");
    }
}
