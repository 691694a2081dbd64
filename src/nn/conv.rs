//! Convolutions: `nn.Conv2d`, `nn.Linear` (a 1x1 conv over [N, in, 1, 1]), `nn.Conv1d(k=1)`
//! and the video convs (PseudoConv3d: a spatial conv per frame, then a temporal conv across
//! frames; FrameConv2d: the spatial conv alone).

use crate::error::Result;
use crate::graph::ValueId;
use crate::ops::conv::{
    pack_conv_weight, pack_temporal_weight, Conv2d as Conv2dOp, ConvInputs, Padding,
    TemporalConv1d, TemporalConvInputs, WeightLayout,
};
use crate::ops::elementwise::UnaryKind;
use crate::tensor::{HostTensor, Tensor};

use super::{Ctx, Loader, Param};

/// How a conv is laid out and strided; the padding is `k / 2` ("same" for odd k) unless
/// [`Conv2d::strided`] says otherwise.
#[derive(Debug, Clone, Copy)]
pub(crate) struct ConvCfg {
    pub stride: usize,
    /// Weights uploaded packed for vec4 output-channel loads ([`pack_conv_weight`]), else as
    /// PyTorch stores them; a chunked forward packs its slices either way.
    pub packed: bool,
    /// Reads `prefix.bias` (else the conv has none).
    pub bias: bool,
}

impl ConvCfg {
    pub fn packed(stride: usize) -> Self {
        ConvCfg {
            stride,
            packed: true,
            bias: true,
        }
    }

    pub fn torch(stride: usize) -> Self {
        ConvCfg {
            stride,
            packed: false,
            bias: true,
        }
    }

    pub fn without_bias(self) -> Self {
        ConvCfg {
            bias: false,
            ..self
        }
    }
}

/// What a conv fuses beyond its own weights.
#[derive(Debug, Clone, Copy, Default)]
pub(crate) struct Fused {
    /// Virtually concatenated after x on channels.
    pub x2: Option<ValueId>,
    /// Added after the conv (shaped like the output).
    pub residual: Option<ValueId>,
    /// Applied last (none: the layer's own, identity unless [`Conv2d::with_act`]).
    pub act: Option<UnaryKind>,
    /// [B, Cout] replacing the layer's bias, one row per clip of the frames view.
    pub bias: Option<ValueId>,
}

/// `nn.Conv2d` (optional bias) on NCHW values; `name` is the node name (the state_dict prefix
/// unless [`Conv2d::named`] says otherwise).
///
/// Its weights are what its [`Loader`] made of them ([`Param`]): uploaded at load by a device
/// loader, for [`Conv2d::forward`] on single tensors; kept on the host by a host loader, for
/// the chunked forward ([`Conv2d::forward_chunks`], `super::chunk`), which slices, packs and
/// uploads them to match each graph's channel chunks under the context's [`super::Chunking`].
#[derive(Clone)]
pub(crate) struct Conv2d {
    pub name: String,
    /// Names the weight slices a chunked forward uploads (the state_dict prefix, or what
    /// [`Conv2d::derived`] was given).
    pub key: String,
    /// [Cout, Cin, k, k] on the host; uploaded packed or as stored (`packed`).
    pub w: Param,
    /// [Cout].
    pub b: Option<Param>,
    pub cout: usize,
    pub(super) k: usize,
    pub(super) stride: usize,
    pub(super) padding: Padding,
    packed: bool,
    /// Fused after the conv (and before a residual).
    pub(super) act: UnaryKind,
}

impl Conv2d {
    /// `prefix.weight` [cout, cin, k, k] and (if `cfg.bias`) `prefix.bias` [cout].
    pub fn load(
        l: &Loader,
        prefix: &str,
        cin: usize,
        cout: usize,
        k: usize,
        cfg: ConvCfg,
    ) -> Result<Self> {
        let w = l.tensor(&format!("{prefix}.weight"), &[cout, cin, k, k])?;
        let b = if cfg.bias {
            Some(l.tensor(&format!("{prefix}.bias"), &[cout])?)
        } else {
            None
        };
        Self::from_tensors(l, prefix, w, b, cfg)
    }

    /// nn.Linear `prefix` [cout, cin] (with bias) as a 1x1 conv laid out by `cfg`, `extra`
    /// [cout] added to the bias when given.
    pub fn load_linear(
        l: &Loader,
        prefix: &str,
        cin: usize,
        cout: usize,
        cfg: ConvCfg,
        extra: Option<&HostTensor>,
    ) -> Result<Self> {
        let w = l.tensor(&format!("{prefix}.weight"), &[cout, cin])?;
        let mut b = l.tensor(&format!("{prefix}.bias"), &[cout])?;
        if let Some(e) = extra {
            for (v, x) in b.data.iter_mut().zip(&e.data) {
                *v += x;
            }
        }
        let w = w.reshape([cout, cin, 1, 1])?;
        Self::from_tensors(l, prefix, w, Some(b), cfg)
    }

    /// From host weights [O, I, k, k] and bias [O] read under `prefix`, kept as the loader
    /// keeps them.
    fn from_tensors(
        l: &Loader,
        prefix: &str,
        w: HostTensor,
        b: Option<HostTensor>,
        cfg: ConvCfg,
    ) -> Result<Self> {
        let (cout, k) = (w.shape[0], w.shape[2]);
        let pack: Option<fn(&HostTensor) -> Result<HostTensor>> =
            cfg.packed.then_some(pack_conv_weight);
        let w = l.keep(&format!("{prefix}.weight"), w, pack)?;
        let b = match b {
            Some(b) => Some(l.keep(&format!("{prefix}.bias"), b, None)?),
            None => None,
        };
        Ok(Conv2d {
            name: prefix.to_string(),
            key: prefix.to_string(),
            w,
            b,
            cout,
            k,
            stride: cfg.stride,
            padding: Padding::Pad(k / 2),
            packed: cfg.packed,
            act: UnaryKind::Identity,
        })
    }

    /// A conv of weights derived on the host (slices, stacks or scaled copies of loaded ones)
    /// [O, I, k, k] and [O], named and keyed `key`, for chunked forwards; stride 1, padding
    /// k / 2, no activation.
    pub fn derived(key: &str, w: HostTensor, b: Option<HostTensor>) -> Self {
        let (cout, k) = (w.shape[0], w.shape[2]);
        Conv2d {
            name: key.to_string(),
            key: key.to_string(),
            w: Param::Host(w),
            b: b.map(Param::Host),
            cout,
            k,
            stride: 1,
            padding: Padding::Pad(k / 2),
            packed: true,
            act: UnaryKind::Identity,
        }
    }

    /// nn.Conv1d(k=1) `prefix` [out, in, 1] as a 1x1 conv (packed), its rows picked (and
    /// reordered) by `rows` when given.
    pub fn load_conv1d_k1(
        l: &Loader,
        prefix: &str,
        cin: usize,
        cout: usize,
        rows: Option<&[usize]>,
    ) -> Result<Self> {
        let w = l.tensor(&format!("{prefix}.weight"), &[cout, cin, 1])?;
        let b = l.tensor(&format!("{prefix}.bias"), &[cout])?;
        let all: Vec<usize>;
        let rows = match rows {
            Some(r) => r,
            None => {
                all = (0..cout).collect();
                &all
            }
        };
        let n = rows.len();
        let w = HostTensor::from_fn([n, cin, 1, 1], |i| w.data[rows[i / cin] * cin + i % cin]);
        let b = HostTensor::from_fn([n], |i| b.data[rows[i]]);
        Self::from_tensors(l, prefix, w, Some(b), ConvCfg::packed(1))
    }

    /// The same layer under another node name.
    pub fn named(mut self, name: impl Into<String>) -> Self {
        self.name = name.into();
        self
    }

    pub fn strided(mut self, stride: usize, padding: Padding) -> Self {
        self.stride = stride;
        self.padding = padding;
        self
    }

    pub fn with_act(mut self, act: UnaryKind) -> Self {
        self.act = act;
        self
    }

    /// The uploaded weight and bias.
    pub fn device_weights(&self) -> Result<(&Tensor, Option<&Tensor>)> {
        let b = match &self.b {
            Some(b) => Some(b.device(&self.key)?),
            None => None,
        };
        Ok((self.w.device(&self.key)?, b))
    }

    /// The host weight [Cout, Cin, k, k] and bias [Cout].
    pub fn host_weights(&self) -> Result<(&HostTensor, Option<&HostTensor>)> {
        let b = match &self.b {
            Some(b) => Some(b.host(&self.key)?),
            None => None,
        };
        Ok((self.w.host(&self.key)?, b))
    }

    pub fn forward(&self, ctx: &mut Ctx, x: ValueId) -> Result<ValueId> {
        self.forward_fused(ctx, x, Fused::default())
    }

    pub fn forward_fused(&self, ctx: &mut Ctx, x: ValueId, f: Fused) -> Result<ValueId> {
        let name = &self.name;
        let (w, b) = self.device_weights()?;
        let mut op = Conv2dOp::new(self.stride, self.padding);
        op.act = f.act.unwrap_or(self.act);
        if self.packed {
            op.weight = WeightLayout::Packed { cout: self.cout };
        }
        let w = ctx.constant(&format!("{name}.weight"), w);
        let b = match (f.bias, b) {
            (Some(cb), _) => {
                let rows = ctx.g.desc(cb).shape[0];
                op.bias_frames = ctx.g.desc(x).shape[0] / rows.max(1);
                Some(cb)
            }
            (None, Some(b)) => Some(ctx.constant(&format!("{name}.bias"), b)),
            (None, None) => None,
        };
        let (op, inputs) = op.with_inputs(ConvInputs {
            x,
            x2: f.x2,
            weight: w,
            bias: b,
            residual: f.residual,
        });
        ctx.g.op(name, op, &inputs)
    }
}

/// nn.Linear [out, in] as a 1x1 conv over [N, in, 1, 1].
pub(crate) struct Linear {
    pub conv: Conv2d,
}

impl Linear {
    pub fn load(l: &Loader, prefix: &str, cin: usize, cout: usize) -> Result<Self> {
        Self::load_with(l, prefix, cin, cout, ConvCfg::packed(1), None)
    }

    /// `load` with the conv layout of `cfg` and `extra` [out] added to the bias.
    pub fn load_with(
        l: &Loader,
        prefix: &str,
        cin: usize,
        cout: usize,
        cfg: ConvCfg,
        extra: Option<&HostTensor>,
    ) -> Result<Self> {
        Ok(Linear {
            conv: Conv2d::load_linear(l, prefix, cin, cout, cfg, extra)?,
        })
    }

    /// [N, in] rows to [N, out], with an optional activation and residual [N, out].
    pub fn forward(
        &self,
        ctx: &mut Ctx,
        x: ValueId,
        act: UnaryKind,
        residual: Option<ValueId>,
    ) -> Result<ValueId> {
        let s = ctx.shape(x);
        let cout = self.conv.cout;
        let xv = ctx.g.reshape(x, [s[0], s[1], 1, 1])?;
        let rv = match residual {
            Some(r) => Some(ctx.g.reshape(r, [s[0], cout, 1, 1])?),
            None => None,
        };
        let f = Fused {
            residual: rv,
            act: Some(act),
            ..Fused::default()
        };
        let y = self.conv.forward_fused(ctx, xv, f)?;
        ctx.g.reshape(y, [s[0], cout])
    }
}

/// The temporal half of a PseudoConv3d: Conv1d(k=3, pad 1) across frames.
struct TemporalConv {
    name: String,
    /// Packed [Cin, 3, 1, round4(Cout)].
    w: Tensor,
    b: Tensor,
    cout: usize,
}

/// `video_conv`: PseudoConv3d (`.spatial_conv` + `.temporal_conv` for k > 1) or FrameConv2d,
/// on clips [B, F, C, H, W].
pub(crate) struct VideoConv {
    spatial: Conv2d,
    temporal: Option<TemporalConv>,
}

impl VideoConv {
    pub fn load(
        l: &Loader,
        prefix: &str,
        cin: usize,
        cout: usize,
        k: usize,
        stride: usize,
        temporal: bool,
    ) -> Result<Self> {
        let cfg = ConvCfg::packed(stride);
        if !temporal {
            return Ok(VideoConv {
                spatial: Conv2d::load(l, prefix, cin, cout, k, cfg)?,
                temporal: None,
            });
        }
        let spatial = Conv2d::load(l, &format!("{prefix}.spatial_conv"), cin, cout, k, cfg)?;
        let temporal = if k > 1 {
            let p = format!("{prefix}.temporal_conv");
            let wkey = format!("{p}.weight");
            let w = l.tensor(&wkey, &[cout, cout, 3])?;
            Some(TemporalConv {
                w: l.upload(&wkey, &pack_temporal_weight(&w)?)?,
                b: l.param(&format!("{p}.bias"), &[cout])?,
                name: p,
                cout,
            })
        } else {
            None
        };
        Ok(VideoConv { spatial, temporal })
    }

    /// The bias [cout] of a video conv's last layer (temporal if it has one), as stored.
    pub fn last_bias(
        l: &Loader,
        prefix: &str,
        cout: usize,
        k: usize,
        temporal: bool,
    ) -> Result<HostTensor> {
        let key = match (temporal, k > 1) {
            (false, _) => format!("{prefix}.bias"),
            (true, true) => format!("{prefix}.temporal_conv.bias"),
            (true, false) => format!("{prefix}.spatial_conv.bias"),
        };
        l.tensor(&key, &[cout])
    }

    pub fn forward(&self, ctx: &mut Ctx, x: ValueId) -> Result<ValueId> {
        self.forward_fused(ctx, x, Fused::default())
    }

    /// `f.x2` (a clip) is virtually concatenated on channels; `f.residual` (a clip shaped like
    /// the output) is added after the last conv, and `f.bias` [B, Cout], if given, replaces the
    /// last conv's bias (both fused into it). `f.act` is not supported.
    pub fn forward_fused(&self, ctx: &mut Ctx, x: ValueId, f: Fused) -> Result<ValueId> {
        let b = ctx.shape(x)[0];
        let xf = ctx.frames_view(x)?;
        let x2f = match f.x2 {
            Some(v) => Some(ctx.frames_view(v)?),
            None => None,
        };
        let Some(t) = &self.temporal else {
            let rf = match f.residual {
                Some(r) => Some(ctx.frames_view(r)?),
                None => None,
            };
            let sf = Fused {
                x2: x2f,
                residual: rf,
                act: None,
                bias: f.bias,
            };
            let y = self.spatial.forward_fused(ctx, xf, sf)?;
            return ctx.clip_view(y, b);
        };
        let sf = Fused {
            x2: x2f,
            ..Fused::default()
        };
        let y = self.spatial.forward_fused(ctx, xf, sf)?;
        let y = ctx.clip_view(y, b)?;
        let w = ctx.constant(&format!("{}.weight", t.name), &t.w);
        let bias = match f.bias {
            Some(cb) => cb,
            None => ctx.constant(&format!("{}.bias", t.name), &t.b),
        };
        let op = TemporalConv1d {
            bias_per_clip: f.bias.is_some(),
            weight: WeightLayout::Packed { cout: t.cout },
            ..TemporalConv1d::new(true)
        };
        let (op, inputs) = op.with_inputs(TemporalConvInputs {
            x: y,
            weight: w,
            bias: Some(bias),
            residual: f.residual,
        });
        ctx.g.op(&t.name, op, &inputs)
    }
}
