//! Conv2d as implicit GEMM (kernel 1/3, stride 1/2, symmetric and SD-VAE asymmetric padding, fused bias/SiLU/residual, virtual concat); the temporal conv1d along frames is in [`temporal`], the Winograd path in [`winograd`].
//!
//! Conv2d inputs ([`ConvInputs`], in this order): `x` [N, C1, H, W], then `x2` [N, C2, H, W] if
//! `concat` (the conv runs over the channel concat [x, x2] without materialising it), then the
//! weight, then `bias` [Cout] if `bias` ([N / f, Cout] with `bias_frames = f`: one row per clip of
//! f frames, how a ResBlock's timestep embedding joins the conv bias), then `residual` (shaped
//! like the output) if `residual`.
//! Epilogue order: out = act(conv + bias) + residual, as UNet/VAE ResBlocks need.
//!
//! The weight is PyTorch's [Cout, Cin, kh, kw], or the packed [Cin, kh, kw, round4(Cout)] from
//! [`pack_conv_weight`] (4 output channels per vec4 load) with `WeightLayout::Packed`.
//!
//! Activations over `max_storage_buffer_binding_size` are handled by splitting the batch over
//! several dispatches, each binding its images' sub-range of every activation tensor.

pub mod temporal;
pub mod winograd;

pub use temporal::{pack_temporal_weight, TemporalConv1d, TemporalConvInputs};

use bytemuck::Zeroable;

use super::contract::{uniform_struct, Kernel, KernelContract};
use super::elementwise::UnaryKind;
use super::inputs::{op_inputs, SlotOrder};
use super::{common_dtype, grid, Bind, Cost, Dispatch, KernelPlan, Op};
use crate::error::{Error, Result};
use crate::gpu::BindingKind::{ReadOnly, ReadWrite};
use crate::gpu::{AdapterClass, BindingKind, Gpu};
use crate::tensor::{HostTensor, TensorDesc};

const SHADER: &str = "conv";
/// x, second input of a fused concat (x again without one), weight, bias, residual (absent ones
/// bound to x), y: conv2d's bindings for every entry, and the temporal conv's on the subgroup GEMM.
const CONV_BINDINGS: &[BindingKind] =
    &[ReadOnly, ReadOnly, ReadOnly, ReadOnly, ReadOnly, ReadWrite];
const CONV_REG: Kernel<Params> = Kernel::new(SHADER, "conv_reg", CONV_BINDINGS);
const CONV_WG: Kernel<Params> = Kernel::new(SHADER, "conv_wg", CONV_BINDINGS);
const CONV_SG8: Kernel<Params> = Kernel::new("conv_sg", "conv_sg8", CONV_BINDINGS);
const CONV_SG8_C32: Kernel<Params> = Kernel::new("conv_sg32", "conv_sg8_c32", CONV_BINDINGS);

pub const KERNELS: &[KernelContract] = &[
    CONV_REG.contract(),
    CONV_WG.contract(),
    CONV_SG8.contract(),
    CONV_SG8_C32.contract(),
    temporal::CONTRACTS[0],
    temporal::CONTRACTS[1],
];

/// Subgroup entries as (kernel, pixels, output channels per 8-lane subgroup): conv_sg8 and, for
/// layers of at most 32 channels, conv_sg8_c32. Their modules only compile where subgroups are
/// enabled.
const SG_BLOCKS: [(Kernel<Params>, usize, usize); 2] = [(CONV_SG8, 32, 64), (CONV_SG8_C32, 64, 32)];
/// Most invocations per subgroup-entry workgroup (8 subgroups).
const SG_WG: u32 = 64;
const WG: u32 = 64;
/// Workgroup entry: tile sizes fixed in conv.wgsl (BM x BN, 256 invocations, 8 KiB staged).
const WG_BM: usize = 64;
const WG_BN: usize = 64;
const WG_THREADS: u32 = 256;
const WG_SHARED_BYTES: u32 = 8192;

/// Spatial zero padding.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Padding {
    /// `p` on every side.
    Pad(usize),
    /// SD-VAE downsample: left 0, right 1, top 0, bottom 1 (torch `F.pad(x, (0, 1, 0, 1))`).
    DownAsym,
}

impl Padding {
    /// (top, bottom, left, right).
    fn sides(self) -> (usize, usize, usize, usize) {
        match self {
            Padding::Pad(p) => (p, p, p, p),
            Padding::DownAsym => (0, 1, 0, 1),
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum WeightLayout {
    /// PyTorch [Cout, Cin, kh, kw].
    Torch,
    /// [`pack_conv_weight`]'s [Cin, kh, kw, round4(Cout)]; Cout is not recoverable from the
    /// padded shape, so it travels here.
    Packed { cout: usize },
}

/// Kernel choice; `None` in the op means "by adapter class".
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ConvTile {
    /// No workgroup memory: `tp` pixels (4 or 8; others round to these) x `4 * tc4` channels
    /// (tc4 1 or 2) per invocation.
    Register { tp: u32, tc4: u32 },
    /// 64 x 64 output tile per workgroup staged through workgroup memory.
    Workgroup,
    /// 32 pixels x 64 channels (or 64 x 32 where that idles fewer channels) per subgroup of
    /// exactly 8 lanes, the pixels' inputs loaded once and broadcast to the lanes. Without 8-lane
    /// subgroups (or with `ARDUP_NO_SUBGROUPS`) it runs `Register { tp: 8, tc4: 2 }`.
    Subgroup8,
    /// Winograd F(4x4, 3x3) ([`winograd`]): input transform, 36 GEMMs on the matmul op's kernel,
    /// output transform with the epilogue. Stride-1 3x3 convs over a multiple of 4 input
    /// channels only; other convs, and convs whose tensors are over the binding limit, run the
    /// adapter's direct kernel.
    Winograd,
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Conv2d {
    pub stride: usize,
    pub padding: Padding,
    pub concat: bool,
    pub bias: bool,
    pub residual: bool,
    pub act: UnaryKind,
    pub weight: WeightLayout,
    /// 0: bias [Cout]. f > 0: bias [N / f, Cout], row n / f for image n.
    pub bias_frames: usize,
    /// Tile override (tests, tuning).
    pub tile: Option<ConvTile>,
    /// Lowers the binding limit used for batch splitting below the adapter's (tests).
    pub max_binding_bytes: Option<u64>,
}

impl Conv2d {
    pub fn new(stride: usize, padding: Padding) -> Self {
        Conv2d {
            stride,
            padding,
            concat: false,
            bias: false,
            residual: false,
            act: UnaryKind::Identity,
            weight: WeightLayout::Torch,
            bias_frames: 0,
            tile: None,
            max_binding_bytes: None,
        }
    }

    /// The position of each input: the one place the flags decide them.
    pub fn input_slots(&self) -> ConvInputs<usize> {
        let mut slot = SlotOrder::new();
        ConvInputs {
            x: slot.required(),
            x2: slot.optional(self.concat),
            weight: slot.required(),
            bias: slot.optional(self.bias),
            residual: slot.optional(self.residual),
        }
    }

    /// This conv with `concat`, `bias` and `residual` set by which of `inputs` are given, and
    /// the inputs in its order: how a graph adds a conv, so that flags and inputs cannot
    /// disagree.
    pub fn with_inputs<T>(mut self, inputs: ConvInputs<T>) -> (Self, Vec<T>) {
        self.concat = inputs.x2.is_some();
        self.bias = inputs.bias.is_some();
        self.residual = inputs.residual.is_some();
        let ordered = inputs
            .positional(self.name(), &self.input_slots())
            .expect("the flags follow the inputs");
        (self, ordered)
    }
}

op_inputs! {
    /// Conv2d's inputs by role (see the module doc for their shapes).
    pub struct ConvInputs<T> {
        x: T,
        /// With `concat`.
        x2: Option<T>,
        weight: T,
        /// With `bias`.
        bias: Option<T>,
        /// With `residual`.
        residual: Option<T>,
    }
}

/// Reorders a PyTorch [Cout, Cin, kh, kw] weight into [Cin, kh, kw, round4(Cout)] (zero padded),
/// so the kernel reads four output channels with one vec4 load. Done once at load time.
pub fn pack_conv_weight(w: &HostTensor) -> Result<HostTensor> {
    let [cout, cin, kh, kw] = dims4("pack_conv_weight", &w.shape)?;
    let c4 = cout.div_ceil(4) * 4;
    let k = cin * kh * kw;
    let mut out = HostTensor::zeros([cin, kh, kw, c4]);
    for co in 0..cout {
        for r in 0..k {
            out.data[r * c4 + co] = w.data[co * k + r];
        }
    }
    Ok(out)
}

/// The bias shape for `n` images: [cout], or [n / frames, cout] (empty if `frames` does not
/// divide `n`).
fn bias_shape(n: usize, cout: usize, frames: usize) -> Vec<usize> {
    match frames {
        0 => vec![cout],
        f if n.is_multiple_of(f) => vec![n / f, cout],
        _ => Vec::new(),
    }
}

/// Bias of output channel `co` of image `n` in a bias of `bias_shape`.
fn bias_value(bias: &HostTensor, n: usize, co: usize, cout: usize, frames: usize) -> f32 {
    match frames {
        0 => bias.data[co],
        f => bias.data[(n / f) * cout + co],
    }
}

fn dims4(op: &str, s: &[usize]) -> Result<[usize; 4]> {
    match s {
        &[a, b, c, d] => Ok([a, b, c, d]),
        _ => Err(Error::shape(
            op,
            format!("expected a rank-4 tensor, found {s:?}"),
        )),
    }
}

/// Everything the conv2d kernels and the CPU reference need, from the input shapes.
#[derive(Debug, Clone, Copy)]
struct Geom {
    n: usize,
    c1: usize,
    c2: usize,
    h: usize,
    w: usize,
    cout: usize,
    k: usize,
    ho: usize,
    wo: usize,
    pad_t: usize,
    pad_l: usize,
}

impl Geom {
    fn ktot(&self) -> usize {
        (self.c1 + self.c2) * self.k * self.k
    }
}

impl Conv2d {
    /// `inputs` by role, and the sizes they give.
    fn geom<'a>(&self, inputs: &'a [TensorDesc]) -> Result<(ConvInputs<&'a TensorDesc>, Geom)> {
        let op = self.name();
        let ins = self.input_slots().take(op, inputs)?;
        if self.stride == 0 {
            return Err(Error::shape(op, "stride must be >= 1"));
        }
        let [n, c1, h, w] = dims4(op, &ins.x.shape)?;
        let c2 = match ins.x2 {
            Some(x2) => {
                let [n2, c2, h2, w2] = dims4(op, &x2.shape)?;
                if [n2, h2, w2] != [n, h, w] {
                    return Err(Error::shape(
                        op,
                        format!(
                            "x2 must be [{n}, C2, {h}, {w}] like x, found {:?}",
                            x2.shape
                        ),
                    ));
                }
                c2
            }
            None => 0,
        };
        let cin = c1 + c2;
        let ws = &ins.weight.shape;
        let (cout, k) = match (self.weight, ws.as_slice()) {
            (WeightLayout::Torch, &[co, ci, kh, kw]) if ci == cin && kh == kw => (co, kh),
            (WeightLayout::Packed { cout }, &[ci, kh, kw, c4])
                if ci == cin && kh == kw && c4 == cout.div_ceil(4) * 4 =>
            {
                (cout, kh)
            }
            _ => {
                let want = match self.weight {
                    WeightLayout::Torch => format!("[Cout, {cin}, k, k]"),
                    WeightLayout::Packed { cout } => {
                        format!("[{cin}, k, k, {}] (packed)", cout.div_ceil(4) * 4)
                    }
                };
                return Err(Error::shape(
                    op,
                    format!("weight must be {want} for C1 + C2 = {c1} + {c2}, found {ws:?}"),
                ));
            }
        };
        if k != 1 && k != 3 {
            return Err(Error::shape(
                op,
                format!("kernel size must be 1 or 3, found {k}"),
            ));
        }
        let (pt, pb, pl, pr) = self.padding.sides();
        if h + pt + pb < k || w + pl + pr < k {
            return Err(Error::shape(
                op,
                format!(
                    "input {h}x{w} with padding {:?} is smaller than the {k}x{k} kernel",
                    self.padding
                ),
            ));
        }
        let ho = (h + pt + pb - k) / self.stride + 1;
        let wo = (w + pl + pr - k) / self.stride + 1;
        if let Some(bias) = ins.bias {
            let want = bias_shape(n, cout, self.bias_frames);
            if want.is_empty() {
                return Err(Error::shape(
                    op,
                    format!(
                        "a bias row per {} images needs N divisible by it, found N = {n}",
                        self.bias_frames
                    ),
                ));
            }
            if bias.shape != want {
                return Err(Error::shape(
                    op,
                    format!("bias must be {want:?}, found {:?}", bias.shape),
                ));
            }
        }
        if let Some(residual) = ins.residual {
            if residual.shape != [n, cout, ho, wo] {
                return Err(Error::shape(
                    op,
                    format!(
                        "residual must match the output [{n}, {cout}, {ho}, {wo}], found {:?}",
                        residual.shape
                    ),
                ));
            }
        }
        let g = Geom {
            n,
            c1,
            c2,
            h,
            w,
            cout,
            k,
            ho,
            wo,
            pad_t: pt,
            pad_l: pl,
        };
        Ok((ins, g))
    }

    fn choose_tile(&self, gpu: &Gpu, g: &Geom) -> ConvTile {
        choose_tile(gpu, self.tile, winograd::fit(self, g))
    }
}

/// The conv kernel for this adapter, or the forced one where it can run; `winograd`: how the
/// conv fits the Winograd path.
fn choose_tile(gpu: &Gpu, forced: Option<ConvTile>, winograd: winograd::Fit) -> ConvTile {
    const LAVAPIPE_REGISTER: ConvTile = ConvTile::Register { tp: 8, tc4: 2 };
    let subgroups = super::matmul::has_8_lane_subgroups(gpu)
        && gpu.limits.max_compute_invocations_per_workgroup >= SG_WG
        && gpu.limits.max_compute_workgroup_size_x >= SG_WG;
    match forced {
        Some(ConvTile::Subgroup8) if !subgroups => return LAVAPIPE_REGISTER,
        Some(ConvTile::Winograd) if winograd == winograd::Fit::Cannot => {
            return choose_tile(gpu, None, winograd)
        }
        Some(t) => return t,
        None => {}
    }
    let l = &gpu.limits;
    let wg_fits = l.max_compute_workgroup_storage_size >= WG_SHARED_BYTES
        && l.max_compute_invocations_per_workgroup >= WG_THREADS
        && l.max_compute_workgroup_size_x >= WG_THREADS;
    match gpu.class {
        // Measured in `bench --kernel conv` against the same layer forced direct (README Speed).
        AdapterClass::Lavapipe if winograd == winograd::Fit::Pays && !gpu.no_winograd => {
            ConvTile::Winograd
        }
        AdapterClass::Lavapipe if subgroups => ConvTile::Subgroup8,
        AdapterClass::Lavapipe => LAVAPIPE_REGISTER,
        _ if wg_fits => ConvTile::Workgroup,
        _ => ConvTile::Register { tp: 4, tc4: 2 },
    }
}

uniform_struct! {
    struct Params {
        n: u32,
        c1: u32,
        c2: u32,
        h: u32,
        w: u32,
        cout: u32,
        ho: u32,
        wo: u32,
        kh: u32,
        kw: u32,
        stride: u32,
        pad_t: u32,
        pad_l: u32,
        ktot: u32,
        cout4: u32,
        wo_tiles: u32,
        co_tiles: u32,
        tiles: u32,
        m_tiles: u32,
        x_off: u32,
        x2_off: u32,
        res_off: u32,
        y_off: u32,
        alpha: f32,
        beta: f32,
        bias_frames: u32,
        img0: u32,
        /// `epilogue_bits` for kernels with RUNTIME_EPILOGUE.
        epilogue: u32,
    }
}

/// The conv epilogue as one uniform word: activation code, then bias (bit 8) and residual (9).
fn epilogue_bits(act: u32, bias: bool, residual: bool) -> u32 {
    act | (bias as u32) << 8 | (residual as u32) << 9
}

/// One dispatch's share of the batch and, per split tensor, its binding sub-range.
struct Chunk {
    n0: usize,
    nb: usize,
}

/// A bound sub-range of a tensor: the binding starts at an aligned byte offset and the kernel
/// skips `shift` elements to reach the chunk's first image.
struct SubRange {
    offset: u64,
    size: u64,
    shift: u32,
}

fn sub_range(per_image: u64, elem: u64, c: &Chunk, align: u64) -> SubRange {
    let start = c.n0 as u64 * per_image;
    let end = (c.n0 + c.nb) as u64 * per_image;
    let offset = start - start % align;
    SubRange {
        offset,
        size: (end - offset).max(4).div_ceil(4) * 4,
        shift: ((start - offset) / elem) as u32,
    }
}

/// Splits `n` images so every (name, bytes per image, total bytes) tensor's chunk fits in
/// `limit` bytes including the alignment slack; one chunk when everything fits whole.
fn split_batch(
    n: usize,
    tensors: &[(&str, u64, u64)],
    limit: u64,
    align: u64,
) -> Result<Vec<Chunk>> {
    if tensors.iter().all(|&(_, _, total)| total <= limit) {
        return Ok(vec![Chunk { n0: 0, nb: n }]);
    }
    let mut per = n;
    for &(name, img, _) in tensors {
        let fit = limit.saturating_sub(align - 1) / img.max(1);
        if fit == 0 {
            return Err(Error::BindingLimit {
                tensor: format!("{name} (one image)"),
                bytes: img,
                limit_name: "max_storage_buffer_binding_size",
                limit,
            });
        }
        per = per.min(fit as usize);
    }
    Ok((0..n)
        .step_by(per)
        .map(|n0| Chunk {
            n0,
            nb: per.min(n - n0),
        })
        .collect())
}

fn binding_limit(gpu: &Gpu, over: Option<u64>) -> u64 {
    let l = gpu.limits.max_storage_buffer_binding_size;
    over.map_or(l, |o| o.min(l))
}

impl Op for Conv2d {
    fn name(&self) -> &'static str {
        "conv2d"
    }

    fn infer(&self, inputs: &[TensorDesc]) -> Result<Vec<TensorDesc>> {
        let (_, g) = self.geom(inputs)?;
        let dtype = common_dtype(self.name(), inputs)?;
        Ok(vec![TensorDesc::new([g.n, g.cout, g.ho, g.wo], dtype)])
    }

    fn plan(&self, gpu: &Gpu, inputs: &[TensorDesc], outputs: &[TensorDesc]) -> Result<KernelPlan> {
        let (ins, g) = self.geom(inputs)?;
        let slots = self.input_slots();
        let dtype = outputs[0].dtype;
        let es = dtype.size() as u64;
        let img = |c: usize, h: usize, w: usize| (c * h * w) as u64 * es;
        let x_img = img(g.c1, g.h, g.w);
        let x2_img = img(g.c2, g.h, g.w);
        let y_img = img(g.cout, g.ho, g.wo);
        let mut split = vec![
            ("x", x_img, ins.x.bytes()),
            ("output", y_img, outputs[0].bytes()),
        ];
        if let Some(x2) = ins.x2 {
            split.push(("x2", x2_img, x2.bytes()));
        }
        if let Some(residual) = ins.residual {
            split.push(("residual", y_img, residual.bytes()));
        }
        let limit = binding_limit(gpu, self.max_binding_bytes);
        let w_bytes = ins.weight.bytes();
        if w_bytes > limit {
            return Err(Error::BindingLimit {
                tensor: "conv2d weight".into(),
                bytes: w_bytes,
                limit_name: "max_storage_buffer_binding_size",
                limit,
            });
        }
        let align = gpu.limits.min_storage_buffer_offset_alignment.max(4) as u64;
        let chunks = split_batch(g.n, &split, limit, align)?;
        let whole = chunks.len() == 1;
        let mut tile = self.choose_tile(gpu, &g);
        if tile == ConvTile::Winograd {
            if let Some(plan) = winograd::plan(self, gpu, &g, inputs, outputs, limit)? {
                return Ok(plan);
            }
            tile = choose_tile(gpu, None, winograd::Fit::Cannot);
        }
        let mut dispatches = Vec::with_capacity(chunks.len());
        for c in &chunks {
            let bind = |slot: usize, per: u64| {
                let b = Bind::input(slot);
                if whole {
                    return (b, 0);
                }
                let r = sub_range(per, es, c, align);
                (b.range(r.offset, r.size), r.shift)
            };
            let (bx, x_off) = bind(slots.x, x_img);
            let (bx2, x2_off) = match slots.x2 {
                Some(i) => bind(i, x2_img),
                None => (bx.clone(), x_off),
            };
            let (bres, res_off) = match slots.residual {
                Some(i) => bind(i, y_img),
                None => (bx.clone(), 0),
            };
            let by = if whole {
                (Bind::output(0), 0)
            } else {
                let r = sub_range(y_img, es, c, align);
                (Bind::output(0).range(r.offset, r.size), r.shift)
            };
            let bbias = Bind::input(slots.bias.unwrap_or(slots.weight));
            let offs = [x_off, x2_off, res_off, by.1];
            dispatches.push(
                self.dispatch(gpu, &g, (c.n0, c.nb), tile, offs, dtype)
                    .bind(bx)
                    .bind(bx2)
                    .bind(Bind::input(slots.weight))
                    .bind(bbias)
                    .bind(bres)
                    .bind(by.0),
            );
        }
        Ok(KernelPlan {
            dispatches,
            ..KernelPlan::default()
        })
    }

    fn cpu(&self, inputs: &[&HostTensor]) -> Result<Vec<HostTensor>> {
        let descs: Vec<_> = inputs
            .iter()
            .map(|t| t.desc(crate::tensor::DType::F32))
            .collect();
        let (_, g) = self.geom(&descs)?;
        let ins = self.input_slots().take(self.name(), inputs)?.copied();
        let w = self.torch_weight(ins.weight, &g);
        let mut out = HostTensor::zeros([g.n, g.cout, g.ho, g.wo]);
        let cin = g.c1 + g.c2;
        let kk = g.k * g.k;
        let pix = |c: usize, n: usize, iy: usize, ix: usize| -> f32 {
            if c < g.c1 {
                ins.x.data[((n * g.c1 + c) * g.h + iy) * g.w + ix]
            } else {
                ins.x2.expect("c >= c1 only with concat").data
                    [((n * g.c2 + c - g.c1) * g.h + iy) * g.w + ix]
            }
        };
        for n in 0..g.n {
            for co in 0..g.cout {
                for oy in 0..g.ho {
                    for ox in 0..g.wo {
                        let mut acc = 0.0f32;
                        for c in 0..cin {
                            for ky in 0..g.k {
                                for kx in 0..g.k {
                                    let iy = (oy * self.stride + ky) as isize - g.pad_t as isize;
                                    let ix = (ox * self.stride + kx) as isize - g.pad_l as isize;
                                    if iy < 0 || ix < 0 || iy >= g.h as isize || ix >= g.w as isize
                                    {
                                        continue;
                                    }
                                    let wv = w[(co * cin + c) * kk + ky * g.k + kx];
                                    acc += wv * pix(c, n, iy as usize, ix as usize);
                                }
                            }
                        }
                        if let Some(b) = ins.bias {
                            acc += bias_value(b, n, co, g.cout, self.bias_frames);
                        }
                        let mut v = self.act.apply(acc);
                        let i = ((n * g.cout + co) * g.ho + oy) * g.wo + ox;
                        if let Some(r) = ins.residual {
                            v += r.data[i];
                        }
                        out.data[i] = v;
                    }
                }
            }
        }
        Ok(vec![out])
    }

    fn cost(&self, inputs: &[TensorDesc], outputs: &[TensorDesc]) -> Cost {
        let flops = self
            .geom(inputs)
            .map(|(_, g)| 2.0 * (g.n * g.ho * g.wo) as f64 * g.cout as f64 * g.ktot() as f64)
            .unwrap_or(0.0);
        Cost {
            flops,
            ..Cost::memory(inputs, outputs)
        }
    }
}

impl Conv2d {
    /// The weight in PyTorch layout, flat, whatever layout the op takes.
    fn torch_weight(&self, w: &HostTensor, g: &Geom) -> Vec<f32> {
        torch_layout(self.weight, w, g.ktot())
    }

    /// The dispatch for images n0..n0 + nb with its params and constants, bindings still to add.
    fn dispatch(
        &self,
        gpu: &Gpu,
        g: &Geom,
        (n0, nb): (usize, usize),
        tile: ConvTile,
        offs: [u32; 4],
        dtype: crate::tensor::DType,
    ) -> Dispatch {
        let (alpha, beta) = match self.act {
            UnaryKind::Affine { alpha, beta } => (alpha, beta),
            _ => (1.0, 0.0),
        };
        let mut p = Params {
            n: nb as u32,
            c1: g.c1 as u32,
            c2: g.c2 as u32,
            h: g.h as u32,
            w: g.w as u32,
            cout: g.cout as u32,
            ho: g.ho as u32,
            wo: g.wo as u32,
            kh: g.k as u32,
            kw: g.k as u32,
            stride: self.stride as u32,
            pad_t: g.pad_t as u32,
            pad_l: g.pad_l as u32,
            ktot: g.ktot() as u32,
            cout4: g.cout.div_ceil(4) as u32,
            x_off: offs[0],
            x2_off: offs[1],
            res_off: offs[2],
            y_off: offs[3],
            alpha,
            beta,
            bias_frames: self.bias_frames as u32,
            img0: n0 as u32,
            ..Zeroable::zeroed()
        };
        let mut flags = vec![
            ("HAS_X2", self.concat as u32),
            (
                "PACKED",
                matches!(self.weight, WeightLayout::Packed { .. }) as u32,
            ),
        ];
        if tile == ConvTile::Subgroup8 {
            p.epilogue = epilogue_bits(self.act.code(), self.bias, self.residual);
            flags.push(("RUNTIME_EPILOGUE", 1));
        } else {
            flags.extend([
                ("ACT", self.act.code()),
                ("HAS_BIAS", self.bias as u32),
                ("HAS_RES", self.residual as u32),
            ]);
        }
        let (kernel, workgroups, tiles) = match tile {
            ConvTile::Register { tp, tc4 } => {
                let (tp, tc4) = (if tp > 4 { 8 } else { 4 }, tc4.clamp(1, 2));
                p.wo_tiles = g.wo.div_ceil(tp as usize) as u32;
                p.co_tiles = g.cout.div_ceil(4 * tc4 as usize) as u32;
                let tiles = (nb * g.ho) as u64 * (p.wo_tiles * p.co_tiles) as u64;
                p.tiles = tiles as u32;
                let win3 = (g.k == 3 && self.stride == 1) as u32;
                (
                    CONV_REG,
                    grid(gpu, tiles.div_ceil(WG as u64)),
                    vec![("WG", WG), ("TP", tp), ("TC4", tc4), ("WIN3", win3)],
                )
            }
            ConvTile::Workgroup => {
                p.m_tiles = (nb * g.ho * g.wo).div_ceil(WG_BM) as u32;
                let tiles = p.m_tiles as u64 * g.cout.div_ceil(WG_BN) as u64;
                p.tiles = tiles as u32;
                (CONV_WG, grid(gpu, tiles), vec![])
            }
            ConvTile::Winograd => unreachable!("plan turns Winograd into a direct tile first"),
            ConvTile::Subgroup8 => {
                let ksize = if matches!(g.k, 1 | 3) { g.k as u32 } else { 0 };
                let (kernel, workgroups, wg) = subgroup_grid(gpu, &mut p, nb * g.ho * g.wo, g.cout);
                (
                    kernel,
                    workgroups,
                    vec![("WG", wg), ("KH", ksize), ("KW", ksize)],
                )
            }
        };
        let mut d = kernel
            .dispatch(dtype, &p)
            .workgroups(workgroups)
            .label(kernel.entry);
        for (k, v) in tiles.into_iter().chain(flags) {
            d = d.constant(k, v as f64);
        }
        d
    }
}

/// Picks the subgroup entry for `pixels` x `cout` outputs (the block that wastes fewest channels,
/// conv_sg8 on ties: it loads fewer inputs per FMA) and the workgroup size; fills the tile counts
/// of `p`. Returns (kernel, workgroups, invocations per workgroup).
fn subgroup_grid(
    gpu: &Gpu,
    p: &mut Params,
    pixels: usize,
    cout: usize,
) -> (Kernel<Params>, [u32; 3], u32) {
    let waste = |co: usize| cout.div_ceil(co) * co - cout;
    let &(kernel, px, co) = SG_BLOCKS
        .iter()
        .min_by_key(|&&(_, _, co)| waste(co))
        .expect("two blocks");
    p.m_tiles = pixels.div_ceil(px) as u32;
    p.co_tiles = cout.div_ceil(co) as u32;
    let tiles = p.m_tiles as u64 * p.co_tiles as u64;
    p.tiles = tiles as u32;
    let per_wg = sg_per_workgroup(tiles);
    (kernel, grid(gpu, tiles.div_ceil(per_wg as u64)), 8 * per_wg)
}

/// Subgroups per workgroup: 8, or 1 on layers with fewer than 32 blocks (deep 4x4 and 8x8
/// layers), so that lavapipe's threads each get several workgroups. Only these two sizes, since
/// every size is another pipeline to create (about 0.7 s each for these unrolled kernels).
fn sg_per_workgroup(tiles: u64) -> u32 {
    if tiles < 32 {
        1
    } else {
        SG_WG / 8
    }
}

/// A conv weight of `k` reduction rows per output channel in PyTorch layout [Cout, k], flat,
/// whatever layout the op takes (the CPU references' view).
fn torch_layout(layout: WeightLayout, w: &HostTensor, k: usize) -> Vec<f32> {
    match layout {
        WeightLayout::Torch => w.data.clone(),
        WeightLayout::Packed { cout } => {
            let c4 = cout.div_ceil(4) * 4;
            let mut t = vec![0.0; cout * k];
            for co in 0..cout {
                for r in 0..k {
                    t[co * k + r] = w.data[r * c4 + co];
                }
            }
            t
        }
    }
}
