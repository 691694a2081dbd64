//! The temporal half of AVDC's pseudo-3D conv ([`TemporalConv1d`]): a conv1d along frames, on
//! conv.wgsl's `temporal` entry or, with 8-lane subgroups, as one GEMM per output frame
//! (temporal_sg.wgsl) or on conv2d's subgroup kernel over the clip read as [B, F, C, H*W].

use bytemuck::Zeroable;

use super::{
    binding_limit, choose_tile, epilogue_bits, pack_conv_weight, split_batch, sub_range,
    subgroup_grid, torch_layout, winograd, Chunk, ConvTile, Params, WeightLayout, SHADER, WG,
};
use crate::error::{Error, Result};
use crate::gpu::BindingKind::{ReadOnly, ReadWrite};
use crate::gpu::Gpu;
use crate::ops::contract::{uniform_struct, Kernel, KernelContract};
use crate::ops::inputs::{op_inputs, SlotOrder};
use crate::ops::{common_dtype, grid, Bind, Cost, Dispatch, KernelPlan, Op};
use crate::tensor::{HostTensor, TensorDesc};

/// x, weight, bias, residual (absent ones bound to x), y.
const KERNEL: Kernel<TParams> = Kernel::new(
    SHADER,
    "temporal",
    &[ReadOnly, ReadOnly, ReadOnly, ReadOnly, ReadWrite],
);
/// The same bindings: one GEMM per output frame over its kt input frames.
const FRAME_GEMM: Kernel<TParams> = Kernel::new(
    "temporal_sg",
    "temporal_mm",
    &[ReadOnly, ReadOnly, ReadOnly, ReadOnly, ReadWrite],
);
pub(super) const CONTRACTS: [KernelContract; 2] = [KERNEL.contract(), FRAME_GEMM.contract()];
/// Frame GEMM block: output channels x pixels per 8-lane subgroup (one per workgroup).
const GEMM_CO: usize = 32;
const GEMM_PX: usize = 64;
/// Temporal entry: pixels x output channels per invocation (4 x TCO in conv.wgsl).
const T_PX: usize = 4;
const T_CO: usize = 4;

/// AVDC pseudo-3D conv, temporal half: x [B, F, C, H, W], weight [Cout, Cin, kt] (PyTorch
/// Conv1d) or packed [Cin, kt, 1, round4(Cout)] ([`pack_conv_weight`] of the [Cout, Cin, kt, 1]
/// view), optional bias [Cout] (or [B, Cout] with `bias_per_clip`), optional residual shaped like
/// the output; zero padding kt/2 along F; output [B, F, Cout, H, W] = conv + bias + residual.
/// Inputs ([`TemporalConvInputs`]): x, weight, [bias], [residual]. Clips over the binding limit
/// are split over B.
///
/// With 8-lane subgroups, a packed weight, and input channels and pixels (H * W) multiples of 4
/// with at least 64 pixels (one full pixel block), each output frame is one GEMM of the weight
/// [Cout, kt * Cin] with its kt input frames, which are contiguous rows in [B, F, C, H*W]
/// (`temporal_mm`, `frame_gemm`); otherwise it runs conv2d's subgroup kernel over the clip read
/// as [B, F, C, H*W] ("frames outer"), the (kt x 1) kernel sliding over frames. The frame GEMM's
/// loads are aligned vec4s with no per-tap index math, where the direct kernel gathers scalars
/// behind padding selects.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct TemporalConv1d {
    pub bias: bool,
    pub bias_per_clip: bool,
    pub residual: bool,
    pub weight: WeightLayout,
    /// `Some(Subgroup8)` or `Some(other)` forces the subgroup GEMM or the plain kernel (tests);
    /// `None` picks by adapter as conv2d does.
    pub tile: Option<ConvTile>,
    /// On the subgroup path, take the frame GEMM wherever its conditions hold (default); false
    /// keeps conv2d's subgroup kernel (tests compare the two).
    pub frame_gemm: bool,
    pub max_binding_bytes: Option<u64>,
}

impl TemporalConv1d {
    /// PyTorch weight layout, no residual, bias [Cout] if `bias`.
    pub fn new(bias: bool) -> Self {
        TemporalConv1d {
            bias,
            bias_per_clip: false,
            residual: false,
            weight: WeightLayout::Torch,
            tile: None,
            frame_gemm: true,
            max_binding_bytes: None,
        }
    }

    /// The position of each input: the one place the flags decide them.
    pub fn input_slots(&self) -> TemporalConvInputs<usize> {
        let mut slot = SlotOrder::new();
        TemporalConvInputs {
            x: slot.required(),
            weight: slot.required(),
            bias: slot.optional(self.bias),
            residual: slot.optional(self.residual),
        }
    }

    /// This conv with `bias` and `residual` set by which of `inputs` are given, and the inputs
    /// in its order (see [`Conv2d::with_inputs`]).
    pub fn with_inputs<T>(mut self, inputs: TemporalConvInputs<T>) -> (Self, Vec<T>) {
        self.bias = inputs.bias.is_some();
        self.residual = inputs.residual.is_some();
        let ordered = inputs
            .positional(self.name(), &self.input_slots())
            .expect("the flags follow the inputs");
        (self, ordered)
    }
}

op_inputs! {
    /// The temporal conv's inputs by role (see [`TemporalConv1d`] for their shapes).
    pub struct TemporalConvInputs<T> {
        x: T,
        weight: T,
        /// With `bias`.
        bias: Option<T>,
        /// With `residual`.
        residual: Option<T>,
    }
}

/// Packs a PyTorch Conv1d weight [Cout, Cin, kt] for `WeightLayout::Packed` temporal convs.
pub fn pack_temporal_weight(w: &HostTensor) -> Result<HostTensor> {
    match w.shape.as_slice() {
        &[co, ci, kt] => pack_conv_weight(&w.clone().reshape([co, ci, kt, 1])?),
        s => Err(Error::shape(
            "pack_temporal_weight",
            format!("expected [Cout, Cin, kt], found {s:?}"),
        )),
    }
}

uniform_struct! {
    struct TParams {
        b: u32,
        f: u32,
        cin: u32,
        cout: u32,
        hw: u32,
        kt: u32,
        pad: u32,
        hw_tiles: u32,
        co_tiles: u32,
        tiles: u32,
        x_off: u32,
        y_off: u32,
        res_off: u32,
        clip0: u32,
        cout4: u32,
        bias_per_clip: u32,
    }
}

/// Sizes of a temporal conv.
#[derive(Debug, Clone, Copy)]
struct TGeom {
    b: usize,
    f: usize,
    cin: usize,
    cout: usize,
    hw: usize,
    kt: usize,
}

impl TemporalConv1d {
    /// `inputs` by role, and the sizes they give.
    fn geom<'a>(
        &self,
        inputs: &'a [TensorDesc],
    ) -> Result<(TemporalConvInputs<&'a TensorDesc>, TGeom)> {
        let op = self.name();
        let ins = self.input_slots().take(op, inputs)?;
        let (b, f, c, h, w) = match ins.x.shape.as_slice() {
            &[b, f, c, h, w] => (b, f, c, h, w),
            s => {
                return Err(Error::shape(
                    op,
                    format!("x must be [B, F, C, H, W], found {s:?}"),
                ))
            }
        };
        let (cout, kt) = match (self.weight, ins.weight.shape.as_slice()) {
            (WeightLayout::Torch, &[co, ci, kt]) if ci == c && kt % 2 == 1 => (co, kt),
            (WeightLayout::Packed { cout }, &[ci, kt, 1, c4])
                if ci == c && kt % 2 == 1 && c4 == cout.div_ceil(4) * 4 =>
            {
                (cout, kt)
            }
            (layout, s) => {
                let want = match layout {
                    WeightLayout::Torch => format!("[Cout, {c}, kt]"),
                    WeightLayout::Packed { cout } => {
                        format!("[{c}, kt, 1, {}] (packed)", cout.div_ceil(4) * 4)
                    }
                };
                return Err(Error::shape(
                    op,
                    format!("weight must be {want} with odd kt, found {s:?}"),
                ));
            }
        };
        if let Some(bias) = ins.bias {
            let want = if self.bias_per_clip {
                vec![b, cout]
            } else {
                vec![cout]
            };
            if bias.shape != want {
                return Err(Error::shape(
                    op,
                    format!("bias must be {want:?}, found {:?}", bias.shape),
                ));
            }
        }
        if let Some(residual) = ins.residual {
            let want = [b, f, cout, h, w];
            if residual.shape != want {
                return Err(Error::shape(
                    op,
                    format!(
                        "residual must match the output {want:?}, found {:?}",
                        residual.shape
                    ),
                ));
            }
        }
        let g = TGeom {
            b,
            f,
            cin: c,
            cout,
            hw: h * w,
            kt,
        };
        Ok((ins, g))
    }

    /// The subgroup GEMM's dispatch for clips c.n0.. (frames outer, kernel kt x 1).
    fn subgroup_dispatch(
        &self,
        gpu: &Gpu,
        g: &TGeom,
        c: &Chunk,
        offs: [u32; 3],
        dtype: crate::tensor::DType,
    ) -> Dispatch {
        let mut p = Params {
            n: c.nb as u32,
            c1: g.cin as u32,
            h: g.f as u32,
            w: g.hw as u32,
            cout: g.cout as u32,
            ho: g.f as u32,
            wo: g.hw as u32,
            kh: g.kt as u32,
            kw: 1,
            stride: 1,
            pad_t: (g.kt / 2) as u32,
            ktot: (g.cin * g.kt) as u32,
            cout4: g.cout.div_ceil(4) as u32,
            x_off: offs[0],
            x2_off: offs[0],
            res_off: offs[1],
            y_off: offs[2],
            alpha: 1.0,
            bias_frames: self.bias_per_clip as u32,
            img0: c.n0 as u32,
            epilogue: epilogue_bits(0, self.bias, self.residual),
            ..Zeroable::zeroed()
        };
        let (kernel, workgroups, wg) = subgroup_grid(gpu, &mut p, c.nb * g.f * g.hw, g.cout);
        let kh = if matches!(g.kt, 1 | 3) {
            g.kt as u32
        } else {
            0
        };
        let constants = [
            ("WG", wg),
            ("KH", kh),
            ("KW", 1),
            ("FRAMES_OUTER", 1),
            ("RUNTIME_EPILOGUE", 1),
            (
                "PACKED",
                matches!(self.weight, WeightLayout::Packed { .. }) as u32,
            ),
        ];
        let mut d = kernel
            .dispatch(dtype, &p)
            .workgroups(workgroups)
            .label("temporal_sg8");
        for (k, v) in constants {
            d = d.constant(k, v as f64);
        }
        d
    }

    /// The uniform of both temporal entries for clips c.n0.., tiled in blocks of (pixels,
    /// output channels), and the number of blocks.
    fn tparams(
        &self,
        g: &TGeom,
        c: &Chunk,
        offs: [u32; 3],
        block: (usize, usize),
    ) -> (TParams, u64) {
        let hw_tiles = g.hw.div_ceil(block.0);
        let co_tiles = g.cout.div_ceil(block.1);
        let tiles = (c.nb * g.f * hw_tiles * co_tiles) as u64;
        let p = TParams {
            b: c.nb as u32,
            f: g.f as u32,
            cin: g.cin as u32,
            cout: g.cout as u32,
            hw: g.hw as u32,
            kt: g.kt as u32,
            pad: (g.kt / 2) as u32,
            hw_tiles: hw_tiles as u32,
            co_tiles: co_tiles as u32,
            tiles: tiles as u32,
            x_off: offs[0],
            res_off: offs[1],
            y_off: offs[2],
            clip0: c.n0 as u32,
            cout4: g.cout.div_ceil(4) as u32,
            bias_per_clip: self.bias_per_clip as u32,
        };
        (p, tiles)
    }

    /// Whether the frame GEMM computes this conv: a packed weight (its rows are the GEMM's
    /// transposed a), input channels and pixels in whole vec4s with the x sub-range starting on
    /// one, and at least one whole block of pixels. Below that lanes idle: on lavapipe phi's 4x4
    /// layer ran at 0.5x the direct kernel, its 8x8 and 16x16 layers at 1.9-3.1x (`bench
    /// --kernel conv`, session 22).
    fn frame_gemm_fits(&self, g: &TGeom, x_off: u32) -> bool {
        self.frame_gemm
            && matches!(self.weight, WeightLayout::Packed { .. })
            && g.cin.is_multiple_of(4)
            && g.hw.is_multiple_of(4)
            && g.hw >= GEMM_PX
            && x_off.is_multiple_of(4)
    }

    /// The frame GEMM's dispatch for clips c.n0..: one 8-lane workgroup per block of 32 output
    /// channels x 64 pixels of each output frame.
    fn frame_gemm_dispatch(
        &self,
        gpu: &Gpu,
        g: &TGeom,
        c: &Chunk,
        offs: [u32; 3],
        dtype: crate::tensor::DType,
    ) -> Dispatch {
        let (p, tiles) = self.tparams(g, c, offs, (GEMM_PX, GEMM_CO));
        FRAME_GEMM
            .dispatch(dtype, &p)
            .constant("HAS_BIAS", self.bias as u32 as f64)
            .constant("HAS_RES", self.residual as u32 as f64)
            .workgroups(grid(gpu, tiles))
            .label("temporal_mm")
    }

    fn plain_dispatch(
        &self,
        gpu: &Gpu,
        g: &TGeom,
        c: &Chunk,
        offs: [u32; 3],
        dtype: crate::tensor::DType,
    ) -> Dispatch {
        let (p, tiles) = self.tparams(g, c, offs, (T_PX, T_CO));
        let packed = matches!(self.weight, WeightLayout::Packed { .. });
        KERNEL
            .dispatch(dtype, &p)
            .constant("WG", WG as f64)
            .constant("HAS_BIAS", self.bias as u32 as f64)
            .constant("HAS_RES", self.residual as u32 as f64)
            .constant("PACKED", packed as u32 as f64)
            .workgroups(grid(gpu, tiles.div_ceil(WG as u64)))
    }

    /// The weight in PyTorch layout [Cout, Cin, kt], flat.
    fn torch_weight(&self, w: &HostTensor, g: &TGeom) -> Vec<f32> {
        torch_layout(self.weight, w, g.cin * g.kt)
    }
}

impl Op for TemporalConv1d {
    fn name(&self) -> &'static str {
        "temporal_conv1d"
    }

    fn infer(&self, inputs: &[TensorDesc]) -> Result<Vec<TensorDesc>> {
        let (ins, g) = self.geom(inputs)?;
        let dtype = common_dtype(self.name(), inputs)?;
        let s = &ins.x.shape;
        Ok(vec![TensorDesc::new(
            [s[0], s[1], g.cout, s[3], s[4]],
            dtype,
        )])
    }

    fn plan(&self, gpu: &Gpu, inputs: &[TensorDesc], outputs: &[TensorDesc]) -> Result<KernelPlan> {
        let (ins, g) = self.geom(inputs)?;
        let slots = self.input_slots();
        let dtype = outputs[0].dtype;
        let es = dtype.size() as u64;
        let x_clip = (g.f * g.cin * g.hw) as u64 * es;
        let y_clip = (g.f * g.cout * g.hw) as u64 * es;
        let limit = binding_limit(gpu, self.max_binding_bytes);
        let align = gpu.limits.min_storage_buffer_offset_alignment.max(4) as u64;
        let mut split = vec![
            ("x", x_clip, ins.x.bytes()),
            ("output", y_clip, outputs[0].bytes()),
        ];
        if let Some(residual) = ins.residual {
            split.push(("residual", y_clip, residual.bytes()));
        }
        let chunks = split_batch(g.b, &split, limit, align)?;
        let whole = chunks.len() == 1;
        let subgroup = choose_tile(gpu, self.tile, winograd::Fit::Cannot) == ConvTile::Subgroup8;
        let mut dispatches = Vec::new();
        for c in &chunks {
            let bind = |b: Bind, per: u64| {
                if whole {
                    return (b, 0);
                }
                let r = sub_range(per, es, c, align);
                (b.range(r.offset, r.size), r.shift)
            };
            let (bx, x_off) = bind(Bind::input(slots.x), x_clip);
            let (bres, res_off) = match slots.residual {
                Some(i) => bind(Bind::input(i), y_clip),
                None => (bx.clone(), 0),
            };
            let (by, y_off) = bind(Bind::output(0), y_clip);
            let bweight = Bind::input(slots.weight);
            let bias = Bind::input(slots.bias.unwrap_or(slots.weight));
            let offs = [x_off, res_off, y_off];
            let d = if subgroup && self.frame_gemm_fits(&g, x_off) {
                self.frame_gemm_dispatch(gpu, &g, c, offs, dtype)
                    .bind(bx)
                    .bind(bweight)
                    .bind(bias)
                    .bind(bres)
                    .bind(by)
            } else if subgroup {
                self.subgroup_dispatch(gpu, &g, c, offs, dtype)
                    .bind(bx.clone())
                    .bind(bx)
                    .bind(bweight)
                    .bind(bias)
                    .bind(bres)
                    .bind(by)
            } else {
                self.plain_dispatch(gpu, &g, c, offs, dtype)
                    .bind(bx)
                    .bind(bweight)
                    .bind(bias)
                    .bind(bres)
                    .bind(by)
            };
            dispatches.push(d);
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
        let x = ins.x;
        let w = self.torch_weight(ins.weight, &g);
        let s = &x.shape;
        let (f, cin, cout, hw, kt) = (g.f, g.cin, g.cout, g.hw, g.kt);
        let mut out = HostTensor::zeros([g.b, f, cout, s[3], s[4]]);
        let pad = kt / 2;
        for bi in 0..g.b {
            for fo in 0..f {
                for co in 0..cout {
                    let bias = match (ins.bias, self.bias_per_clip) {
                        (None, _) => 0.0,
                        (Some(b), false) => b.data[co],
                        (Some(b), true) => b.data[bi * cout + co],
                    };
                    for px in 0..hw {
                        let mut acc = 0.0f32;
                        for dt in 0..kt {
                            let fi = fo as isize + dt as isize - pad as isize;
                            if fi < 0 || fi >= f as isize {
                                continue;
                            }
                            for ci in 0..cin {
                                let xv = x.data[((bi * f + fi as usize) * cin + ci) * hw + px];
                                acc += w[(co * cin + ci) * kt + dt] * xv;
                            }
                        }
                        let i = ((bi * f + fo) * cout + co) * hw + px;
                        let res = ins.residual.map_or(0.0, |r| r.data[i]);
                        out.data[i] = acc + bias + res;
                    }
                }
            }
        }
        Ok(vec![out])
    }

    fn cost(&self, inputs: &[TensorDesc], outputs: &[TensorDesc]) -> Cost {
        let flops = self
            .geom(inputs)
            .map(|(_, g)| 2.0 * (g.b * g.f * g.hw) as f64 * (g.cout * g.cin * g.kt) as f64)
            .unwrap_or(0.0);
        Cost {
            flops,
            ..Cost::memory(inputs, outputs)
        }
    }
}
