//! Model components and the networks built from them.

pub mod unet;
