//! The one graph-building vocabulary, after candle-transformers' `nn`: typed layers (one struct
//! per PyTorch module) made by `load(&loader, prefix, ...)` and applied by
//! `forward(&mut ctx, x)`, so a model reads like its PyTorch twin.
//!
//! - [`Loader`] reads every tensor by state_dict key against the shape the layer expects and
//!   uploads it re-tiled for the kernels; [`Loader::finish`] reports every missing, misshapen
//!   and unused key in one error.
//! - [`Ctx`] is the per-forward state: the graph, the device, the storage dtype and the parity
//!   taps.
//! - Layers: [`Conv2d`], [`Linear`], [`VideoConv`], [`GroupNorm`]; for the text encoders
//!   [`MatmulLinear`], [`LayerNorm`], [`RmsNorm`], [`Embedding`], [`SelfAttention`]. A layer
//!   keeps its weights as its loader leaves them ([`Param`]): uploaded at load by a device
//!   loader, or on the host by a host loader ([`Loader::host`]).
//! - Channel chunking, for a [`Ctx`] with a [`Chunking`] policy: activations as channel chunks
//!   ([`Act`]) so none outgrows one binding, and host weights sliced and uploaded to match, by
//!   the chunked forwards of the same [`Conv2d`] and [`GroupNorm`]
//!   ([`Conv2d::forward_chunks`], [`GroupNorm::forward_chunks`]) and by [`SpatialAttention`]
//!   and [`Ctx::upsample2x`].

mod chunk;
mod conv;
mod ctx;
mod loader;
mod norm;
mod transformer;

pub(crate) use chunk::{slice_rows, Act, Chunking, SpatialAttention, UploadCache, WeightMode};
pub(crate) use conv::{Conv2d, ConvCfg, Fused, Linear, VideoConv};
pub(crate) use ctx::Ctx;
pub(crate) use loader::{Loader, Param, Source};
pub(crate) use norm::GroupNorm;
pub(crate) use transformer::{Embedding, LayerNorm, MatmulLinear, RmsNorm, SelfAttention};
