//! Fused flash-style attention: online softmax with f32 state, multi-head layouts, bias, causal
//! mask, text key/value prefix.
//!
//! Inputs ([`AttentionInputs`]), in order (only the parts the op is configured for are present):
//! 1. self q, k, v, by [`SelfLayout`]: `Tokens` and `Temporal` take three tensors q, k, v;
//!    `ChannelFirstQkv` and `TokenQkv` take one `qkv` tensor that is read as q, k and v at
//!    different offsets;
//! 2. `bias` [heads, Tq, Tk] if [`Attention::with_bias`], added to the self logits of every batch;
//! 3. the prefix if [`Attention::with_prefix`]: `Tokens` takes prefix_k and prefix_v
//!    [B, L, H*D]; `ChannelFirstKv` takes one `encoder_kv` [B, 2*H*D, L] (GLIDE, per head [k; v]);
//! 4. `prefix_mask` [B, L] (1 = keep, 0 = padding) if the prefix is masked.
//!
//! Prefix keys are attended as if concatenated before the self keys; neither the bias nor the
//! causal mask touches them. The causal mask is aligned top-left: query t sees self keys 0..=t.

use super::contract::{self, uniform_struct, KernelContract};
use super::inputs::{op_inputs, SlotOrder};
use super::matmul::has_8_lane_subgroups;
use super::{common_dtype, grid, Bind, Cost, KernelPlan, Op};
use crate::error::{Error, Result};
use crate::gpu::BindingKind::{ReadOnly, ReadWrite};
use crate::gpu::{AdapterClass, BindingKind, Gpu};
use crate::tensor::{HostTensor, TensorDesc};

const SHADER: &str = "attention";
/// The subgroup kernel's module: it only compiles where subgroups are enabled.
const SUBGROUP_SHADER: &str = "attention_sg";
/// Lanes `rows_sg8` is written for.
const SUBGROUP_LANES: u32 = 8;
/// Private accumulator vec4s in the shader (`MAX_D4`), so the largest head dim is 128.
pub const MAX_HEAD_DIM: usize = 128;
/// Workgroup vec4<f32> slots per shared tile (`TILE4`); two tiles = 16 KiB.
const TILE4: usize = 512;
/// Below this many queries per (batch, head) a shared tile would serve too few rows.
const MIN_TILED_TQ: usize = 32;

/// A strided view of a [batch1, batch2, head, token, dim] tensor inside a flat buffer (elements).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Strided {
    pub offset: usize,
    pub batch1: usize,
    pub batch2: usize,
    pub head: usize,
    pub token: usize,
    pub dim: usize,
}

impl Strided {
    fn at(&self, b1: usize, b2: usize, h: usize, t: usize, d: usize) -> usize {
        self.offset
            + b1 * self.batch1
            + b2 * self.batch2
            + h * self.head
            + t * self.token
            + d * self.dim
    }

    /// Every head row is contiguous and starts on a 4-element boundary.
    fn vec4_rows(&self) -> bool {
        self.dim == 1
            && [self.offset, self.batch1, self.batch2, self.head, self.token]
                .iter()
                .all(|s| s % 4 == 0)
    }
}

/// Channel order of ADM's fused qkv (a 1x1 conv output [N, 3*H*D, T], or the same channels
/// token-major from a matmul).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum QkvOrder {
    /// QKVAttentionLegacy: per head, channels [q(D), k(D), v(D)] (reshape(N*H, 3*D, T)).
    Legacy,
    /// QKVAttention: q of all heads, then k, then v (chunk(3) on channels).
    New,
}

/// How the self q, k, v and the output are laid out.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SelfLayout {
    /// q [B, Tq, H*D], k and v [B, Tk, H*D]; output [B, Tq, H*D].
    Tokens,
    /// One tensor qkv [N, 3*H*D, T]; output [N, H*D, T] (channel = head * D + dim).
    ChannelFirstQkv(QkvOrder),
    /// One tensor qkv [N, T, 3*H*D] (the same channels token-major, so head rows are
    /// contiguous and load as vectors); output channel-first [N, H*D, T] as `ChannelFirstQkv`.
    TokenQkv(QkvOrder),
    /// q, k, v [B, F, H*D, Hh, W] (clip layout), attention over F for every (b, pixel); output
    /// the same shape.
    Temporal,
}

/// How the key/value prefix (already-projected text tokens) is laid out.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PrefixLayout {
    /// prefix_k and prefix_v [B, L, H*D].
    Tokens,
    /// One tensor encoder_kv [B, 2*H*D, L], per head channels [k(D), v(D)] (GLIDE).
    ChannelFirstKv,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Prefix {
    pub layout: PrefixLayout,
    /// A [B, L] key padding mask input follows the prefix.
    pub masked: bool,
}

/// Multi-head attention softmax(scale * q k^T + bias) v over [prefix keys ; self keys].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Attention {
    pub heads: usize,
    pub layout: SelfLayout,
    /// Logit scale; `None` is 1/sqrt(D).
    pub scale: Option<f32>,
    pub causal: bool,
    pub bias: bool,
    pub prefix: Option<Prefix>,
    /// Kernel override (tests and benchmarks); `None` picks by adapter class and shape.
    pub kernel: Option<AttnKernel>,
}

/// The kernels of the family.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum AttnKernel {
    /// One query row per invocation, K/V read from storage (short sequences).
    Rows,
    /// `Rows` with a workgroup per (batch, head) whose 8-lane subgroups load eight keys at once
    /// and broadcast them (lavapipe). Runs `Rows` without 8-lane subgroups and on the temporal
    /// layout, whose neighbouring queries have different keys.
    Subgroup8,
    /// A workgroup of query rows shares K/V tiles in workgroup memory (GPUs, long sequences).
    Tiled,
}

impl Attention {
    pub fn new(heads: usize, layout: SelfLayout) -> Self {
        Attention {
            heads,
            layout,
            scale: None,
            causal: false,
            bias: false,
            prefix: None,
            kernel: None,
        }
    }

    pub fn kernel(mut self, kernel: AttnKernel) -> Self {
        self.kernel = Some(kernel);
        self
    }

    /// Transformer layout: separate q, k, v tensors [B, T, H*D].
    pub fn tokens(heads: usize) -> Self {
        Self::new(heads, SelfLayout::Tokens)
    }

    /// ADM AttentionBlock: one qkv tensor [N, 3*H*D, T] from the 1x1 conv.
    pub fn adm(heads: usize, order: QkvOrder) -> Self {
        Self::new(heads, SelfLayout::ChannelFirstQkv(order))
    }

    /// Temporal attention over the frames of [B, F, H*D, Hh, W] clips.
    pub fn temporal(heads: usize) -> Self {
        Self::new(heads, SelfLayout::Temporal)
    }

    pub fn scale(mut self, scale: f32) -> Self {
        self.scale = Some(scale);
        self
    }

    pub fn causal(mut self) -> Self {
        self.causal = true;
        self
    }

    pub fn with_bias(mut self) -> Self {
        self.bias = true;
        self
    }

    pub fn with_prefix(mut self, layout: PrefixLayout, masked: bool) -> Self {
        self.prefix = Some(Prefix { layout, masked });
        self
    }

    /// ADM AttentionBlock on a token-major qkv [N, T, 3*H*D] (a matmul of the frames).
    pub fn adm_tokens(heads: usize, order: QkvOrder) -> Self {
        Self::new(heads, SelfLayout::TokenQkv(order))
    }

    /// The position of each input: the one place the layouts and flags decide them.
    pub fn input_slots(&self) -> AttentionInputs<usize> {
        let fused = matches!(
            self.layout,
            SelfLayout::ChannelFirstQkv(_) | SelfLayout::TokenQkv(_)
        );
        let prefix = |layout| self.prefix.is_some_and(|p| p.layout == layout);
        let mut slot = SlotOrder::new();
        AttentionInputs {
            qkv: slot.optional(fused),
            q: slot.optional(!fused),
            k: slot.optional(!fused),
            v: slot.optional(!fused),
            bias: slot.optional(self.bias),
            prefix_k: slot.optional(prefix(PrefixLayout::Tokens)),
            prefix_v: slot.optional(prefix(PrefixLayout::Tokens)),
            encoder_kv: slot.optional(prefix(PrefixLayout::ChannelFirstKv)),
            prefix_mask: slot.optional(self.prefix.is_some_and(|p| p.masked)),
        }
    }

    /// This attention with `bias` and `prefix` set by which of `inputs` are given, and the
    /// inputs in its order (see [`crate::ops::conv::Conv2d::with_inputs`]). The self inputs
    /// must be the layout's (`qkv`, or `q`, `k` and `v`), which no input can choose.
    pub fn with_inputs<T>(mut self, inputs: AttentionInputs<T>) -> Result<(Self, Vec<T>)> {
        let tokens = inputs.prefix_k.is_some() || inputs.prefix_v.is_some();
        let layout = match (tokens, inputs.encoder_kv.is_some()) {
            (false, false) => None,
            (true, false) => Some(PrefixLayout::Tokens),
            (false, true) => Some(PrefixLayout::ChannelFirstKv),
            (true, true) => {
                return Err(Error::shape(
                    self.name(),
                    "a prefix given both as prefix_k / prefix_v and as encoder_kv",
                ))
            }
        };
        self.bias = inputs.bias.is_some();
        self.prefix = layout.map(|layout| Prefix {
            layout,
            masked: inputs.prefix_mask.is_some(),
        });
        let ordered = inputs.positional(self.name(), &self.input_slots())?;
        Ok((self, ordered))
    }
}

op_inputs! {
    /// Attention's inputs by role (see the module doc for their shapes).
    pub struct AttentionInputs<T> {
        /// The one self tensor of `ChannelFirstQkv` and `TokenQkv`.
        qkv: Option<T>,
        /// The self tensors of `Tokens` and `Temporal`.
        q: Option<T>,
        k: Option<T>,
        v: Option<T>,
        /// With `bias`.
        bias: Option<T>,
        /// A `PrefixLayout::Tokens` prefix.
        prefix_k: Option<T>,
        prefix_v: Option<T>,
        /// A `PrefixLayout::ChannelFirstKv` prefix.
        encoder_kv: Option<T>,
        /// With a masked prefix.
        prefix_mask: Option<T>,
    }
}

impl<T> AttentionInputs<T> {
    /// One fused qkv tensor, nothing else yet.
    pub fn fused(qkv: T) -> Self {
        AttentionInputs {
            qkv: Some(qkv),
            ..Self::none()
        }
    }

    /// Separate q, k and v, nothing else yet.
    pub fn separate(q: T, k: T, v: T) -> Self {
        AttentionInputs {
            q: Some(q),
            k: Some(k),
            v: Some(v),
            ..Self::none()
        }
    }

    fn none() -> Self {
        AttentionInputs {
            qkv: None,
            q: None,
            k: None,
            v: None,
            bias: None,
            prefix_k: None,
            prefix_v: None,
            encoder_kv: None,
            prefix_mask: None,
        }
    }
}

/// Sizes and views of one configured attention, resolved from the input shapes.
#[derive(Debug, Clone, Default)]
struct Resolved {
    n_b1: usize,
    n_b2: usize,
    tq: usize,
    tk: usize,
    d: usize,
    plen: usize,
    q: Strided,
    k: Strided,
    v: Strided,
    o: Strided,
    pk: Strided,
    pv: Strided,
    /// The inputs the kernel reads as q, k, v, bias, prefix k, prefix v and prefix mask (one
    /// tensor may serve several), from `Attention::input_slots`.
    q_in: usize,
    k_in: usize,
    v_in: usize,
    bias_in: Option<usize>,
    pk_in: Option<usize>,
    pv_in: Option<usize>,
    mask_in: Option<usize>,
    out_shape: Vec<usize>,
}

fn head_dim(op: &str, what: &str, channels: usize, heads: usize) -> Result<usize> {
    if heads == 0 || channels == 0 || !channels.is_multiple_of(heads) {
        return Err(Error::shape(
            op,
            format!(
                "{what} has {channels} channels, expected a positive multiple of {heads} heads"
            ),
        ));
    }
    Ok(channels / heads)
}

fn expect_rank(op: &str, what: &str, d: &TensorDesc, rank: usize) -> Result<()> {
    if d.rank() != rank {
        return Err(Error::shape(
            op,
            format!("{what} must have rank {rank}, found {:?}", d.shape),
        ));
    }
    Ok(())
}

fn expect_shape(op: &str, what: &str, d: &TensorDesc, want: &[usize]) -> Result<()> {
    if d.shape != want {
        return Err(Error::shape(
            op,
            format!("{what} expected {want:?}, found {:?}", d.shape),
        ));
    }
    Ok(())
}

impl Attention {
    fn resolve(&self, inputs: &[TensorDesc]) -> Result<Resolved> {
        let op = "attention";
        let slots = self.input_slots();
        let ins = slots.zip(slots.take(op, inputs)?);
        common_dtype(op, inputs)?;
        let (mut r, self_in) = match (self.layout, ins.qkv, ins.q, ins.k, ins.v) {
            (SelfLayout::Tokens, _, Some(q), Some(k), Some(v)) => {
                (self.resolve_tokens(q.1, k.1, v.1)?, [q.0, k.0, v.0])
            }
            (SelfLayout::Temporal, _, Some(q), Some(k), Some(v)) => {
                (self.resolve_temporal(q.1, k.1, v.1)?, [q.0, k.0, v.0])
            }
            (SelfLayout::ChannelFirstQkv(order), Some((i, qkv)), ..) => {
                (self.resolve_adm(qkv, order, false)?, [i; 3])
            }
            (SelfLayout::TokenQkv(order), Some((i, qkv)), ..) => {
                (self.resolve_adm(qkv, order, true)?, [i; 3])
            }
            _ => unreachable!("input_slots gives every layout its self inputs"),
        };
        [r.q_in, r.k_in, r.v_in] = self_in;
        if let Some((i, bias)) = ins.bias {
            let want = [self.heads, r.tq, r.tk];
            expect_shape(op, "bias [heads, Tq, Tk]", bias, &want)?;
            r.bias_in = Some(i);
        }
        self.resolve_prefix(&mut r, &ins)?;
        Ok(r)
    }

    fn resolve_tokens(&self, q: &TensorDesc, k: &TensorDesc, v: &TensorDesc) -> Result<Resolved> {
        let op = "attention";
        for (what, d) in [("q", q), ("k", k), ("v", v)] {
            expect_rank(op, &format!("{what} [B, T, H*D]"), d, 3)?;
        }
        let (b, tq, c) = (q.shape[0], q.shape[1], q.shape[2]);
        let d = head_dim(op, "q", c, self.heads)?;
        let tk = k.shape[1];
        if k.shape[2] != c {
            return Err(Error::shape(
                op,
                format!(
                    "head dim mismatch: q {:?} vs k {:?} with {} heads",
                    q.shape, k.shape, self.heads
                ),
            ));
        }
        expect_shape(op, "k [B, Tk, H*D]", k, &[b, tk, c])?;
        expect_shape(op, "v (same as k)", v, &k.shape)?;
        let view = |t: usize| Strided {
            offset: 0,
            batch1: t * c,
            batch2: 0,
            head: d,
            token: c,
            dim: 1,
        };
        Ok(Resolved {
            n_b1: b,
            n_b2: 1,
            tq,
            tk,
            d,
            q: view(tq),
            k: view(tk),
            v: view(tk),
            o: view(tq),
            out_shape: q.shape.clone(),
            ..Default::default()
        })
    }

    /// `tokens`: qkv is [N, T, 3*H*D] instead of [N, 3*H*D, T]; the output is channel-first
    /// either way.
    fn resolve_adm(&self, qkv: &TensorDesc, order: QkvOrder, tokens: bool) -> Result<Resolved> {
        let op = "attention";
        let what = if tokens {
            "qkv [N, T, 3*H*D]"
        } else {
            "qkv [N, 3*H*D, T]"
        };
        expect_rank(op, what, qkv, 3)?;
        let (n, c3, t) = if tokens {
            (qkv.shape[0], qkv.shape[2], qkv.shape[1])
        } else {
            (qkv.shape[0], qkv.shape[1], qkv.shape[2])
        };
        if c3 % 3 != 0 {
            return Err(Error::shape(
                op,
                format!("qkv channels must be 3*H*D, found {what} = {:?}", qkv.shape),
            ));
        }
        let c = c3 / 3;
        let d = head_dim(op, "qkv (per third)", c, self.heads)?;
        // Channel of (part, head, dim): legacy interleaves per head, new groups by part.
        let (part_ch, head_ch) = match order {
            QkvOrder::Legacy => (d, 3 * d),
            QkvOrder::New => (c, d),
        };
        // Element strides of one channel and one token.
        let (ch, tok) = if tokens { (1, c3) } else { (t, 1) };
        let view = |part: usize| Strided {
            offset: part * part_ch * ch,
            batch1: c3 * t,
            batch2: 0,
            head: head_ch * ch,
            token: tok,
            dim: ch,
        };
        Ok(Resolved {
            n_b1: n,
            n_b2: 1,
            tq: t,
            tk: t,
            d,
            q: view(0),
            k: view(1),
            v: view(2),
            o: Strided {
                offset: 0,
                batch1: c * t,
                batch2: 0,
                head: d * t,
                token: 1,
                dim: t,
            },
            out_shape: vec![n, c, t],
            ..Default::default()
        })
    }

    fn resolve_temporal(&self, q: &TensorDesc, k: &TensorDesc, v: &TensorDesc) -> Result<Resolved> {
        let op = "attention";
        expect_rank(op, "q [B, F, C, H, W]", q, 5)?;
        let s = &q.shape;
        expect_shape(op, "k (same as q)", k, s)?;
        expect_shape(op, "v (same as q)", v, s)?;
        let (b, f, c, pixels) = (s[0], s[1], s[2], s[3] * s[4]);
        let d = head_dim(op, "q", c, self.heads)?;
        let view = Strided {
            offset: 0,
            batch1: f * c * pixels,
            batch2: 1,
            head: d * pixels,
            token: c * pixels,
            dim: pixels,
        };
        Ok(Resolved {
            n_b1: b,
            n_b2: pixels,
            tq: f,
            tk: f,
            d,
            q: view,
            k: view,
            v: view,
            o: view,
            out_shape: s.clone(),
            ..Default::default()
        })
    }

    /// Fills the prefix views and inputs, if the op has a prefix.
    fn resolve_prefix(
        &self,
        r: &mut Resolved,
        ins: &AttentionInputs<(usize, &TensorDesc)>,
    ) -> Result<()> {
        let op = "attention";
        let c = self.heads * r.d;
        match (ins.prefix_k, ins.prefix_v, ins.encoder_kv) {
            (Some((k_in, pk)), Some((v_in, pv)), _) => {
                expect_rank(op, "prefix_k [B, L, H*D]", pk, 3)?;
                let l = pk.shape[1];
                expect_shape(op, "prefix_k [B, L, H*D]", pk, &[r.n_b1, l, c])?;
                expect_shape(op, "prefix_v [B, L, H*D]", pv, &[r.n_b1, l, c])?;
                let view = Strided {
                    offset: 0,
                    batch1: l * c,
                    batch2: 0,
                    head: r.d,
                    token: c,
                    dim: 1,
                };
                (r.plen, r.pk, r.pv) = (l, view, view);
                (r.pk_in, r.pv_in) = (Some(k_in), Some(v_in));
            }
            (_, _, Some((kv_in, kv))) => {
                expect_rank(op, "encoder_kv [B, 2*H*D, L]", kv, 3)?;
                let l = kv.shape[2];
                expect_shape(op, "encoder_kv [B, 2*H*D, L]", kv, &[r.n_b1, 2 * c, l])?;
                let view = |part: usize| Strided {
                    offset: part * r.d * l,
                    batch1: 2 * c * l,
                    batch2: 0,
                    head: 2 * r.d * l,
                    token: 1,
                    dim: l,
                };
                (r.plen, r.pk, r.pv) = (l, view(0), view(1));
                (r.pk_in, r.pv_in) = (Some(kv_in), Some(kv_in));
            }
            _ => return Ok(()),
        }
        if r.plen == 0 {
            return Err(Error::shape(
                op,
                "the key/value prefix has no tokens (L = 0)",
            ));
        }
        if let Some((i, mask)) = ins.prefix_mask {
            expect_shape(op, "prefix_mask [B, L]", mask, &[r.n_b1, r.plen])?;
            r.mask_in = Some(i);
        }
        Ok(())
    }

    fn scale_for(&self, d: usize) -> f32 {
        self.scale.unwrap_or(1.0 / (d as f32).sqrt())
    }
}

uniform_struct! {
    struct Lay {
        off: u32,
        b1: u32,
        b2: u32,
        head: u32,
        tok: u32,
        dim: u32,
        pad0: u32,
        pad1: u32,
    }
}

impl From<Strided> for Lay {
    fn from(s: Strided) -> Self {
        Lay {
            off: s.offset as u32,
            b1: s.batch1 as u32,
            b2: s.batch2 as u32,
            head: s.head as u32,
            tok: s.token as u32,
            dim: s.dim as u32,
            pad0: 0,
            pad1: 0,
        }
    }
}

uniform_struct! {
    struct Params {
        n_b1: u32,
        n_b2: u32,
        heads: u32,
        tq: u32,
        tk: u32,
        d: u32,
        plen: u32,
        scale: f32,
        rows: u32,
        pad0: u32,
        pad1: u32,
        pad2: u32,
        q: Lay,
        k: Lay,
        v: Lay,
        o: Lay,
        pk: Lay,
        pv: Lay,
    }
}

/// q, k, v, bias, prefix k, prefix v, prefix mask (absent ones bound to q), out.
const BINDINGS: &[BindingKind] = &[
    ReadOnly, ReadOnly, ReadOnly, ReadOnly, ReadOnly, ReadOnly, ReadOnly, ReadWrite,
];
const ROWS: contract::Kernel<Params> = contract::Kernel::new(SHADER, "rows", BINDINGS);
const ROWS_SG8: contract::Kernel<Params> =
    contract::Kernel::new(SUBGROUP_SHADER, "rows_sg8", BINDINGS);
const TILED: contract::Kernel<Params> = contract::Kernel::new(SHADER, "tiled", BINDINGS);

pub const KERNELS: &[KernelContract] = &[ROWS.contract(), ROWS_SG8.contract(), TILED.contract()];

/// Which kernel runs and its workgroup size.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Kernel {
    Rows { wg: u32 },
    RowsSg8 { wg: u32 },
    Tiled { wg: u32, bk: u32 },
}

fn choose_kernel(gpu: &Gpu, forced: Option<AttnKernel>, r: &Resolved, d4: usize) -> Kernel {
    let tile_bytes = 2 * TILE4 as u64 * 16;
    let shared_ok = gpu.limits.max_compute_workgroup_storage_size as u64 >= tile_bytes;
    let wg = 64.min(
        gpu.limits
            .max_compute_invocations_per_workgroup
            .min(gpu.limits.max_compute_workgroup_size_x),
    );
    let tiled = Kernel::Tiled {
        wg,
        bk: ((TILE4 / d4) / 4 * 4).max(4) as u32,
    };
    // Queries of one (batch, head) per workgroup, in whole subgroups, so short sequences leave
    // few lanes idle; it needs the workgroups' queries to share keys (no second batch axis).
    let lanes = SUBGROUP_LANES;
    let sg8 = (has_8_lane_subgroups(gpu) && r.n_b2 == 1 && wg >= lanes).then(|| Kernel::RowsSg8 {
        wg: ((r.tq as u32).div_ceil(lanes) * lanes).clamp(lanes, wg / lanes * lanes),
    });
    let rows = Kernel::Rows { wg };
    match (forced, gpu.class) {
        (Some(AttnKernel::Tiled), _) if shared_ok => tiled,
        (Some(AttnKernel::Subgroup8), _) => sg8.unwrap_or(rows),
        (Some(_), _) => rows,
        // Shared memory and barriers cost more than they save on llvmpipe; its SIMD lanes want
        // independent rows and few storage loads.
        (None, AdapterClass::Lavapipe) => sg8.unwrap_or(rows),
        (None, _) if shared_ok && r.tq >= MIN_TILED_TQ => tiled,
        (None, _) => rows,
    }
}

impl Op for Attention {
    fn name(&self) -> &'static str {
        "attention"
    }

    fn infer(&self, inputs: &[TensorDesc]) -> Result<Vec<TensorDesc>> {
        let r = self.resolve(inputs)?;
        if r.d > MAX_HEAD_DIM {
            return Err(Error::shape(
                self.name(),
                format!("head dim {} exceeds the supported {MAX_HEAD_DIM}", r.d),
            ));
        }
        Ok(vec![TensorDesc::new(r.out_shape, inputs[0].dtype)])
    }

    fn plan(&self, gpu: &Gpu, inputs: &[TensorDesc], outputs: &[TensorDesc]) -> Result<KernelPlan> {
        let r = self.resolve(inputs)?;
        let d4 = r.d.div_ceil(4);
        let rows = r.n_b1 * r.n_b2 * self.heads * r.tq;
        if rows > u32::MAX as usize {
            return Err(Error::shape(
                self.name(),
                format!("{rows} query rows exceed u32 indexing"),
            ));
        }
        let params = Params {
            n_b1: r.n_b1 as u32,
            n_b2: r.n_b2 as u32,
            heads: self.heads as u32,
            tq: r.tq as u32,
            tk: r.tk as u32,
            d: r.d as u32,
            plen: r.plen as u32,
            scale: self.scale_for(r.d),
            rows: rows as u32,
            pad0: 0,
            pad1: 0,
            pad2: 0,
            q: r.q.into(),
            k: r.k.into(),
            v: r.v.into(),
            o: r.o.into(),
            pk: r.pk.into(),
            pv: r.pv.into(),
        };
        let mut views = vec![r.q, r.k, r.v];
        if self.prefix.is_some() {
            views.extend([r.pk, r.pv]);
        }
        let vec = r.d % 4 == 0 && views.iter().all(Strided::vec4_rows);
        let kernel = choose_kernel(gpu, self.kernel, &r, d4);
        let groups = (r.n_b1 * r.n_b2 * self.heads) as u64;
        let per_group = |wg: u32| groups * (r.tq as u64).div_ceil(wg as u64);
        let (declared, wg, workgroups) = match kernel {
            Kernel::Rows { wg } => (ROWS, wg, (rows as u64).div_ceil(wg as u64)),
            Kernel::RowsSg8 { wg } => (ROWS_SG8, wg, per_group(wg)),
            Kernel::Tiled { wg, .. } => (TILED, wg, per_group(wg)),
        };
        let opt = |i: Option<usize>| Bind::input(i.unwrap_or(r.q_in));
        let mut dispatch = declared
            .dispatch(outputs[0].dtype, &params)
            .label(declared.entry);
        if let Kernel::Tiled { bk, .. } = kernel {
            dispatch = dispatch.constant("BK", bk as f64);
        }
        Ok(KernelPlan::single(
            dispatch
                .constant("WG", wg as f64)
                .constant("D4", d4 as f64)
                .constant("VEC", vec as u32 as f64)
                .constant("CAUSAL", self.causal as u32 as f64)
                .constant("HAS_BIAS", self.bias as u32 as f64)
                .constant("HAS_PREFIX", self.prefix.is_some() as u32 as f64)
                .constant("HAS_MASK", r.mask_in.is_some() as u32 as f64)
                .bind(Bind::input(r.q_in))
                .bind(Bind::input(r.k_in))
                .bind(Bind::input(r.v_in))
                .bind(opt(r.bias_in))
                .bind(opt(r.pk_in))
                .bind(opt(r.pv_in))
                .bind(opt(r.mask_in))
                .bind(Bind::output(0))
                .workgroups(grid(gpu, workgroups)),
        ))
    }

    fn cpu(&self, inputs: &[&HostTensor]) -> Result<Vec<HostTensor>> {
        let descs: Vec<TensorDesc> = inputs
            .iter()
            .map(|t| t.desc(crate::tensor::DType::F32))
            .collect();
        let r = self.resolve(&descs)?;
        let mut out = HostTensor::zeros(r.out_shape.clone());
        let scale = self.scale_for(r.d);
        for b1 in 0..r.n_b1 {
            for b2 in 0..r.n_b2 {
                for h in 0..self.heads {
                    for t in 0..r.tq {
                        self.cpu_row(&r, inputs, scale, [b1, b2, h, t], &mut out.data);
                    }
                }
            }
        }
        Ok(vec![out])
    }

    fn cost(&self, inputs: &[TensorDesc], outputs: &[TensorDesc]) -> Cost {
        let Ok(r) = self.resolve(inputs) else {
            return Cost::memory(inputs, outputs);
        };
        let pairs = (r.n_b1 * r.n_b2 * self.heads * r.tq * (r.tk + r.plen)) as f64;
        Cost {
            flops: 4.0 * pairs * r.d as f64,
            ..Cost::memory(inputs, outputs)
        }
    }
}

impl Attention {
    /// One query row by the textbook formula: all logits, max-subtracted softmax, weighted sum.
    fn cpu_row(
        &self,
        r: &Resolved,
        x: &[&HostTensor],
        scale: f32,
        at: [usize; 4],
        out: &mut [f32],
    ) {
        let [b1, b2, h, t] = at;
        let q = &x[r.q_in].data;
        let dot = |src: &[f32], view: &Strided, j: usize| -> f32 {
            (0..r.d)
                .map(|d| q[r.q.at(b1, b2, h, t, d)] * src[view.at(b1, b2, h, j, d)])
                .sum()
        };
        // (logit, value source, value view, key index) of every visible key.
        let mut keys: Vec<(f32, &[f32], Strided, usize)> = Vec::new();
        if let (Some(pk), Some(pv)) = (r.pk_in, r.pv_in) {
            for j in 0..r.plen {
                let keep = r.mask_in.is_none_or(|m| x[m].data[b1 * r.plen + j] != 0.0);
                if keep {
                    keys.push((dot(&x[pk].data, &r.pk, j) * scale, &x[pv].data, r.pv, j));
                }
            }
        }
        let end = if self.causal { r.tk.min(t + 1) } else { r.tk };
        for j in 0..end {
            let bias = r
                .bias_in
                .map_or(0.0, |bi| x[bi].data[(h * r.tq + t) * r.tk + j]);
            keys.push((
                dot(&x[r.k_in].data, &r.k, j) * scale + bias,
                &x[r.v_in].data,
                r.v,
                j,
            ));
        }
        let max = keys.iter().map(|k| k.0).fold(f32::NEG_INFINITY, f32::max);
        let weights: Vec<f32> = keys.iter().map(|k| (k.0 - max).exp()).collect();
        let sum: f32 = weights.iter().sum();
        for d in 0..r.d {
            let a: f32 = keys
                .iter()
                .zip(&weights)
                .map(|((_, src, view, j), w)| w * src[view.at(b1, b2, h, *j, d)])
                .sum();
            out[r.o.at(b1, b2, h, t, d)] = if sum > 0.0 { a / sum } else { 0.0 };
        }
    }
}
