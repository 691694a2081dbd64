//! The one graph-building vocabulary, after candle-transformers' `nn`: typed layers (one struct
//! per PyTorch module) made by `load(&loader, prefix, ...)` and applied by
//! `forward(&mut ctx, x)`, so a model reads like its PyTorch twin.
//!
//! - [`Loader`] reads every tensor by state_dict key against the shape the layer expects and
//!   uploads it re-tiled for the kernels; [`Loader::finish`] reports every missing, misshapen
//!   and unused key in one error.
//! - [`Ctx`] is the per-forward state: the graph, the device, the storage dtype and the parity
//!   taps.
//! - Layers: [`Conv2d`], [`Linear`], [`VideoConv`], [`GroupNorm`].

mod conv;
mod ctx;
mod loader;
mod norm;

pub(crate) use conv::{Conv2d, ConvCfg, Fused, Linear, VideoConv};
pub(crate) use ctx::Ctx;
pub(crate) use loader::{Loader, Source};
pub(crate) use norm::GroupNorm;

mod transformer;
pub(crate) use transformer::{Embedding, LayerNorm, MatmulLinear, RmsNorm, SelfAttention};
