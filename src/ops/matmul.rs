//! Matmul and batched matmul (transposes, bias, fused activation), tiled and register-blocked, with a
//! per-adapter tile table.
//!
//! Inputs ([`MatmulInputs`]): `a` [batch.., M, K] ([batch.., K, M] with `trans_a`), `b`
//! [batch.., K, N] ([batch.., N, K] with `trans_b`, the Linear weight layout), and with `bias` a
//! third input [N].
//! Batch dims broadcast numpy-style. Output [batch.., M, N] = act(alpha * a b + bias).

use bytemuck::Zeroable;

use super::contract::{uniform_struct, Kernel, KernelContract};
use super::elementwise::{broadcast_shape, UnaryKind};
use super::inputs::{op_inputs, SlotOrder};
use super::{common_dtype, grid, Bind, Cost, KernelPlan, Op};
use crate::error::{Error, Result};
use crate::gpu::BindingKind::{ReadOnly, ReadWrite};
use crate::gpu::{AdapterClass, BindingKind, Gpu};
use crate::tensor::{HostTensor, TensorDesc};

const SHADER: &str = "matmul";
/// The subgroup kernel's module: it only compiles where subgroups are enabled.
const SUBGROUP_SHADER: &str = "matmul_sg";
/// Lanes `Tiles::Subgroup8` is written for.
const SUBGROUP_LANES: u32 = 8;
const MAX_BATCH_RANK: usize = 8;

uniform_struct! {
    struct Params {
        m: u32,
        n: u32,
        k: u32,
        batch: u32,
        tiles_n: u32,
        tiles_m: u32,
        batch_rank: u32,
        _pad0: u32,
        alpha: f32,
        act_alpha: f32,
        act_beta: f32,
        _pad1: u32,
        out_batch: [u32; 8],
        a_bstride: [u32; 8],
        b_bstride: [u32; 8],
    }
}

/// a, b, bias (a again without one; HAS_BIAS = false never reads it), c.
const BINDINGS: &[BindingKind] = &[ReadOnly, ReadOnly, ReadOnly, ReadWrite];
const MM_SG8: Kernel<Params> = Kernel::new(SUBGROUP_SHADER, "mm_sg8", BINDINGS);
const MM_SG8_R64: Kernel<Params> = Kernel::new(SUBGROUP_SHADER, "mm_sg8_r64", BINDINGS);
const MM_V8: Kernel<Params> = Kernel::new(SHADER, "mm_v8", BINDINGS);
const MM_V8_SCALAR: Kernel<Params> = Kernel::new(SHADER, "mm_v8_scalar", BINDINGS);
const MM_REG: Kernel<Params> = Kernel::new(SHADER, "mm_reg", BINDINGS);
const MM_TILED: Kernel<Params> = Kernel::new(SHADER, "mm_tiled", BINDINGS);

pub const KERNELS: &[KernelContract] = &[
    MM_SG8.contract(),
    MM_SG8_R64.contract(),
    MM_V8.contract(),
    MM_V8_SCALAR.contract(),
    MM_REG.contract(),
    MM_TILED.contract(),
];

/// Which kernel and blocking a matmul uses (`mm_v8` / `mm_reg` / `mm_tiled` in
/// shaders/matmul.wgsl, `mm_sg8` in shaders/matmul_sg.wgsl).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Tiles {
    /// Subgroups of exactly 8 lanes each compute a `rows` x 64 block (`rows` 32: `mm_sg8`, 64:
    /// `mm_sg8_r64`, the same arithmetic per element), a's rows loaded once per subgroup and
    /// broadcast to the lanes; `sg_x` x `sg_y` subgroups per workgroup. Needs the same vec4
    /// alignment as `Vec8`; without 8-lane subgroups (or with `ARDUP_NO_SUBGROUPS=1`) it runs
    /// `Vec8 { wg: 64, wg_x: 8 }`, and on shapes without the vec4 path that kernel's fallback.
    Subgroup8 { sg_x: u32, sg_y: u32, rows: u32 },
    /// No workgroup memory, a fixed 8x8 block per invocation with every operand read as vec4;
    /// `wg` invocations per workgroup, `wg_x` of them across column blocks. Needs K and both
    /// operands' contiguous axes to be multiples of 4; other shapes run `Register` with the same
    /// workgroup and an 8x8 block.
    Vec8 { wg: u32, wg_x: u32 },
    /// No workgroup memory. `wg` invocations per workgroup, `wg_x` of them across column blocks;
    /// each invocation accumulates 4*`rq` rows x 4*`cq` columns (`rq * cq <= 8`).
    Register {
        wg: u32,
        wg_x: u32,
        rq: u32,
        cq: u32,
    },
    /// 64x64 output tile per 256-invocation workgroup, K staged 16 at a time through 8 KiB of
    /// workgroup memory, 4x4 outputs per invocation.
    Workgroup,
}

/// Workgroup memory `Tiles::Workgroup` declares (two 16x64 f32 tiles).
const TILED_WORKGROUP_BYTES: u32 = 2 * 16 * 64 * 4;
const TILED_INVOCATIONS: u32 = 256;
const TILED_EDGE: usize = 64;

impl Tiles {
    /// The tile table: CPU Vulkan wants register blocks, no barriers and as few storage loads as
    /// possible (each is a loop over its 8 SIMD lanes, while a subgroup broadcast is one shuffle);
    /// GPUs want shared tiles.
    pub fn for_class(class: AdapterClass) -> Tiles {
        match class {
            AdapterClass::Lavapipe => Tiles::Subgroup8 {
                sg_x: 4,
                sg_y: 2,
                rows: 64,
            },
            _ => Tiles::Workgroup,
        }
    }

    /// What the lavapipe table used before subgroups, and `Subgroup8`'s fallback.
    const VEC8_DEFAULT: Tiles = Tiles::Vec8 { wg: 64, wg_x: 8 };

    /// Steps down to what the device allows: the shared tile needs 256 invocations and 8 KiB.
    fn fit(self, gpu: &Gpu) -> Tiles {
        let l = &gpu.limits;
        let invocations = l
            .max_compute_invocations_per_workgroup
            .min(l.max_compute_workgroup_size_x);
        match self {
            Tiles::Workgroup
                if invocations >= TILED_INVOCATIONS
                    && l.max_compute_workgroup_storage_size >= TILED_WORKGROUP_BYTES =>
            {
                self
            }
            Tiles::Workgroup => Tiles::Register {
                wg: invocations.clamp(1, 64),
                wg_x: 1,
                rq: 1,
                cq: 1,
            },
            Tiles::Register { wg, wg_x, rq, cq } => {
                let (wg, wg_x) = fit_workgroup(wg, wg_x, invocations);
                Tiles::Register {
                    wg,
                    wg_x,
                    rq: rq.clamp(1, 8),
                    cq: cq.clamp(1, (8 / rq.clamp(1, 8)).min(4)),
                }
            }
            Tiles::Vec8 { wg, wg_x } => {
                let (wg, wg_x) = fit_workgroup(wg, wg_x, invocations);
                Tiles::Vec8 { wg, wg_x }
            }
            Tiles::Subgroup8 { sg_x, sg_y, rows } => {
                let (sg_x, sg_y) = (sg_x.max(1), sg_y.max(1));
                let rows = if rows > 32 { 64 } else { 32 };
                if has_8_lane_subgroups(gpu) && SUBGROUP_LANES * sg_x * sg_y <= invocations {
                    Tiles::Subgroup8 { sg_x, sg_y, rows }
                } else {
                    Tiles::VEC8_DEFAULT.fit(gpu)
                }
            }
        }
    }

    /// Invocations per workgroup of the register and subgroup kernels.
    fn workgroup_size(self) -> Option<u32> {
        match self {
            Tiles::Register { wg, .. } | Tiles::Vec8 { wg, .. } => Some(wg),
            Tiles::Subgroup8 { sg_x, sg_y, .. } => Some(SUBGROUP_LANES * sg_x * sg_y),
            Tiles::Workgroup => None,
        }
    }

    /// `Vec8` and `Subgroup8` become the guarded register kernel when the shape has no aligned
    /// vec4 path.
    fn for_shape(self, vec4_ok: bool) -> Tiles {
        match self {
            Tiles::Vec8 { wg, wg_x } if !vec4_ok => Tiles::Register {
                wg,
                wg_x,
                rq: 2,
                cq: 2,
            },
            Tiles::Subgroup8 { .. } if !vec4_ok => Tiles::VEC8_DEFAULT.for_shape(false),
            _ => self,
        }
    }

    /// No more subgroups per workgroup than an m x n output needs: on a small matrix the others
    /// would only compute clamped copies of its last rows and columns (the phi UNet's qkv of 16
    /// tokens x 192 channels: 3 of `for_class`'s 8 subgroups, 2.5x faster on lavapipe). The
    /// 64-row block only where it computes few more rows than 32-row blocks would
    /// ([`subgroup_rows`]).
    fn within(self, m: usize, n: usize) -> Tiles {
        match self {
            Tiles::Subgroup8 { sg_x, sg_y, rows } => {
                let rows = rows.min(subgroup_rows(m) as u32);
                Tiles::Subgroup8 {
                    sg_x: sg_x.min(n.div_ceil(64).max(1) as u32),
                    sg_y: sg_y.min(m.div_ceil(rows as usize).max(1) as u32),
                    rows,
                }
            }
            _ => self,
        }
    }

    /// Output rows x columns one workgroup covers.
    fn edge(self) -> (usize, usize) {
        match self {
            Tiles::Register { wg, wg_x, rq, cq } => {
                (((wg / wg_x) * rq * 4) as usize, (wg_x * cq * 4) as usize)
            }
            Tiles::Vec8 { wg, wg_x } => (((wg / wg_x) * 8) as usize, (wg_x * 8) as usize),
            Tiles::Subgroup8 { sg_x, sg_y, rows } => ((sg_y * rows) as usize, (sg_x * 64) as usize),
            Tiles::Workgroup => (TILED_EDGE, TILED_EDGE),
        }
    }
}

/// Subgroups are enabled and always exactly 8 lanes wide (lavapipe at 256 bits: one SIMD vector).
pub(crate) fn has_8_lane_subgroups(gpu: &Gpu) -> bool {
    gpu.supports_subgroups()
        && gpu.info.subgroup_min_size == SUBGROUP_LANES
        && gpu.info.subgroup_max_size == SUBGROUP_LANES
}

/// Rows of the subgroup kernel's block for an m-row matrix: 64 (1.36-1.4x the 32-row block's
/// rate on lavapipe) unless that computes over a third more rows than 32-row blocks would (m <=
/// 32, or just over a multiple of 64 such as 96).
pub(crate) fn subgroup_rows(m: usize) -> usize {
    if 3 * m.div_ceil(64) * 64 <= 4 * m.div_ceil(32) * 32 {
        64
    } else {
        32
    }
}

/// Workgroup size within the device's invocation limit, a multiple of the column count.
fn fit_workgroup(wg: u32, wg_x: u32, invocations: u32) -> (u32, u32) {
    let wg = wg.min(invocations).max(1);
    let wg_x = wg_x.clamp(1, wg);
    (wg - wg % wg_x, wg_x)
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Matmul {
    pub trans_a: bool,
    pub trans_b: bool,
    /// A third input [N] is added to every row.
    pub bias: bool,
    /// Applied after alpha and bias.
    pub act: UnaryKind,
    pub alpha: f32,
    /// Forces a kernel instead of the adapter's tile-table entry (tests, tuning).
    pub tiles: Option<Tiles>,
}

impl Default for Matmul {
    fn default() -> Self {
        Matmul {
            trans_a: false,
            trans_b: false,
            bias: false,
            act: UnaryKind::Identity,
            alpha: 1.0,
            tiles: None,
        }
    }
}

op_inputs! {
    /// The matmul's inputs by role (see the module doc for their shapes).
    pub struct MatmulInputs<T> {
        a: T,
        b: T,
        /// With `bias`.
        bias: Option<T>,
    }
}

/// The matrix dims and batch geometry of one matmul.
struct Geometry {
    m: usize,
    n: usize,
    k: usize,
    batch: Vec<usize>,
    a_bstride: Vec<usize>,
    b_bstride: Vec<usize>,
}

impl Geometry {
    fn count(&self) -> usize {
        self.batch.iter().product()
    }

    /// Element offsets of batch `bi`'s a and b matrices.
    fn offsets(&self, bi: usize) -> (usize, usize) {
        let (mut rem, mut oa, mut ob) = (bi, 0, 0);
        for d in (0..self.batch.len()).rev() {
            let i = rem % self.batch[d];
            rem /= self.batch[d];
            oa += i * self.a_bstride[d];
            ob += i * self.b_bstride[d];
        }
        (oa, ob)
    }
}

/// Strides (in matrices of `matrix` elements) of `dims` seen through the broadcast to `out`.
fn batch_strides(dims: &[usize], out: &[usize], matrix: usize) -> Vec<usize> {
    let off = out.len() - dims.len();
    let mut strides = vec![0; out.len()];
    let mut s = matrix;
    for i in (0..dims.len()).rev() {
        strides[off + i] = if dims[i] == 1 { 0 } else { s };
        s *= dims[i];
    }
    strides
}

fn pack(v: &[usize]) -> [u32; 8] {
    let mut a = [0u32; 8];
    for (d, x) in a.iter_mut().zip(v) {
        *d = *x as u32;
    }
    a
}

impl Matmul {
    /// `y = x W^T + b` with `W` [N, K] as stored by PyTorch's Linear.
    pub fn linear() -> Matmul {
        Matmul {
            trans_b: true,
            bias: true,
            ..Matmul::default()
        }
    }

    pub fn with_act(mut self, act: UnaryKind) -> Matmul {
        self.act = act;
        self
    }

    pub fn with_tiles(mut self, tiles: Tiles) -> Matmul {
        self.tiles = Some(tiles);
        self
    }

    /// The position of each input: the one place `bias` decides them.
    pub fn input_slots(&self) -> MatmulInputs<usize> {
        let mut slot = SlotOrder::new();
        MatmulInputs {
            a: slot.required(),
            b: slot.required(),
            bias: slot.optional(self.bias),
        }
    }

    /// This matmul with `bias` set by whether `inputs` has one, and the inputs in its order
    /// (see [`crate::ops::conv::Conv2d::with_inputs`]).
    pub fn with_inputs<T>(mut self, inputs: MatmulInputs<T>) -> (Self, Vec<T>) {
        self.bias = inputs.bias.is_some();
        let ordered = inputs
            .positional(self.name(), &self.input_slots())
            .expect("the flag follows the inputs");
        (self, ordered)
    }

    fn geometry(&self, a: &[usize], b: &[usize]) -> Result<Geometry> {
        let op = self.name();
        if a.len() < 2 || b.len() < 2 {
            return Err(Error::shape(
                op,
                format!("a and b need at least 2 dims, got a {a:?} and b {b:?}"),
            ));
        }
        let (ra, ca) = (a[a.len() - 2], a[a.len() - 1]);
        let (rb, cb) = (b[b.len() - 2], b[b.len() - 1]);
        let (m, ka) = if self.trans_a { (ca, ra) } else { (ra, ca) };
        let (kb, n) = if self.trans_b { (cb, rb) } else { (rb, cb) };
        if ka != kb {
            return Err(Error::shape(
                op,
                format!(
                    "inner dims differ: a {a:?}{} has K = {ka}, b {b:?}{} has K = {kb}",
                    if self.trans_a { " (transposed)" } else { "" },
                    if self.trans_b { " (transposed)" } else { "" },
                ),
            ));
        }
        let (ba, bb) = (&a[..a.len() - 2], &b[..b.len() - 2]);
        let batch = broadcast_shape(op, ba, bb)?;
        if batch.len() > MAX_BATCH_RANK {
            return Err(Error::shape(
                op,
                format!("{} batch dims > {MAX_BATCH_RANK}", batch.len()),
            ));
        }
        Ok(Geometry {
            m,
            n,
            k: ka,
            a_bstride: batch_strides(ba, &batch, m * ka),
            b_bstride: batch_strides(bb, &batch, ka * n),
            batch,
        })
    }

    fn epilogue(&self, acc: f32, bias: f32) -> f32 {
        self.act.apply(self.alpha * acc + bias)
    }

    fn params(&self, g: &Geometry, tiles: Tiles) -> Params {
        let (rows, cols) = tiles.edge();
        let (act_alpha, act_beta) = match self.act {
            UnaryKind::Affine { alpha, beta } => (alpha, beta),
            _ => (1.0, 0.0),
        };
        Params {
            m: g.m as u32,
            n: g.n as u32,
            k: g.k as u32,
            batch: g.count() as u32,
            tiles_n: g.n.div_ceil(cols) as u32,
            tiles_m: g.m.div_ceil(rows) as u32,
            batch_rank: g.batch.len() as u32,
            alpha: self.alpha,
            act_alpha,
            act_beta,
            out_batch: pack(&g.batch),
            a_bstride: pack(&g.a_bstride),
            b_bstride: pack(&g.b_bstride),
            ..Zeroable::zeroed()
        }
    }
}

impl Op for Matmul {
    fn name(&self) -> &'static str {
        "matmul"
    }

    fn infer(&self, inputs: &[TensorDesc]) -> Result<Vec<TensorDesc>> {
        let ins = self.input_slots().take(self.name(), inputs)?;
        let dtype = common_dtype(self.name(), inputs)?;
        let g = self.geometry(&ins.a.shape, &ins.b.shape)?;
        if let Some(bias) = ins.bias.filter(|b| b.shape != [g.n]) {
            return Err(Error::shape(
                self.name(),
                format!("bias must be [{}] (N), got {:?}", g.n, bias.shape),
            ));
        }
        let mut shape = g.batch.clone();
        shape.extend([g.m, g.n]);
        Ok(vec![TensorDesc::new(shape, dtype)])
    }

    fn plan(&self, gpu: &Gpu, inputs: &[TensorDesc], outputs: &[TensorDesc]) -> Result<KernelPlan> {
        let slots = self.input_slots();
        let ins = slots.take(self.name(), inputs)?;
        let g = self.geometry(&ins.a.shape, &ins.b.shape)?;
        let a_vec = if self.trans_a { g.m } else { g.k } % 4 == 0;
        let b_vec = if self.trans_b { g.k } else { g.n } % 4 == 0;
        let mut tiles = self
            .tiles
            .unwrap_or_else(|| Tiles::for_class(gpu.class))
            .fit(gpu)
            .for_shape(a_vec && b_vec && g.k % 4 == 0);
        if self.tiles.is_none() {
            tiles = tiles.within(g.m, g.n);
        }
        let params = self.params(&g, tiles);
        let workgroups = params.tiles_n as u64 * params.tiles_m as u64 * params.batch as u64;
        let kernel = match tiles {
            Tiles::Subgroup8 { rows: 64, .. } => MM_SG8_R64,
            Tiles::Subgroup8 { .. } => MM_SG8,
            Tiles::Vec8 { .. } if g.n % 4 == 0 => MM_V8,
            Tiles::Vec8 { .. } => MM_V8_SCALAR,
            Tiles::Register { .. } => MM_REG,
            Tiles::Workgroup => MM_TILED,
        };
        let mut d = kernel
            .dispatch(outputs[0].dtype, &params)
            .constant("TRANS_A", self.trans_a as u8 as f64)
            .constant("TRANS_B", self.trans_b as u8 as f64)
            .constant("HAS_BIAS", self.bias as u8 as f64)
            .constant("ACT", self.act.code() as f64);
        if let Some(wg) = tiles.workgroup_size() {
            d = d.constant("WG", wg as f64);
        }
        match tiles {
            Tiles::Register { wg_x, rq, cq, .. } => {
                d = d
                    .constant("A_VEC", a_vec as u8 as f64)
                    .constant("B_VEC", b_vec as u8 as f64)
                    .constant("WG_X", wg_x as f64)
                    .constant("RQ", rq as f64)
                    .constant("CQ", cq as f64);
            }
            Tiles::Vec8 { wg_x, .. } => d = d.constant("WG_X", wg_x as f64),
            Tiles::Subgroup8 { sg_x, .. } => d = d.constant("SG_X", sg_x as f64),
            Tiles::Workgroup => {}
        }
        Ok(KernelPlan::single(
            d.bind(Bind::input(slots.a))
                .bind(Bind::input(slots.b))
                .bind(Bind::input(slots.bias.unwrap_or(slots.a)))
                .bind(Bind::output(0))
                .workgroups(grid(gpu, workgroups)),
        ))
    }

    fn cpu(&self, inputs: &[&HostTensor]) -> Result<Vec<HostTensor>> {
        let ins = self.input_slots().take(self.name(), inputs)?.copied();
        let (a, b) = (ins.a, ins.b);
        let g = self.geometry(&a.shape, &b.shape)?;
        let (m, n, k) = (g.m, g.n, g.k);
        let a_at = |base: usize, i: usize, kk: usize| {
            a.data[base + if self.trans_a { kk * m + i } else { i * k + kk }]
        };
        let b_at = |base: usize, kk: usize, j: usize| {
            b.data[base + if self.trans_b { j * k + kk } else { kk * n + j }]
        };
        let bias = |j: usize| ins.bias.map_or(0.0, |bias| bias.data[j]);
        let mut data = Vec::with_capacity(g.count() * m * n);
        for bi in 0..g.count() {
            let (oa, ob) = g.offsets(bi);
            for i in 0..m {
                for j in 0..n {
                    let acc: f32 = (0..k).map(|kk| a_at(oa, i, kk) * b_at(ob, kk, j)).sum();
                    data.push(self.epilogue(acc, bias(j)));
                }
            }
        }
        let mut shape = g.batch.clone();
        shape.extend([m, n]);
        Ok(vec![HostTensor { shape, data }])
    }

    fn cost(&self, inputs: &[TensorDesc], outputs: &[TensorDesc]) -> Cost {
        let a = &inputs[self.input_slots().a];
        let k = if self.trans_a { a.dim(-2) } else { a.dim(-1) };
        Cost {
            flops: 2.0 * outputs[0].numel() as f64 * k as f64,
            ..Cost::memory(inputs, outputs)
        }
    }
}
