//! Model components: what they expect of weight files ([`weights`], over the file format of
//! [`crate::weights`]), tokenisation ([`tokenizer`]), and the networks built from them.
//!
//! Every network reads one safetensors file per component (`vae.safetensors`,
//! `text_encoder.safetensors`, ...) with PyTorch state_dict keys and layouts; its architecture
//! comes from the file's `__metadata__` (`python/ardup_ref/export.py` writes both).

pub mod idm;
pub mod taesd;
pub mod text;
pub mod tokenizer;
pub mod unet;
pub mod vae;
pub mod weights;

pub use tokenizer::{TextTokenizer, TokenBatch};
pub use weights::{KeyMap, Mapped, TextEmbeddings, WeightFile, WeightMeta, WeightSpec};
