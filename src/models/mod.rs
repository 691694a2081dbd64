//! Model components built from weight files: the KL-VAE ([`vae`]) and the TAESD preview decoder
//! ([`taesd`]), on the chunked conv-net builder ([`net`]).

pub mod net;
pub mod taesd;
pub mod vae;
