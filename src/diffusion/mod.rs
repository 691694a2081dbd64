//! Diffusion: schedules ([`schedule`]), the unrolled one-submit DDIM/DDPM sampler
//! ([`sampler`]) and the UNet as its denoiser with classifier-free guidance ([`unet`]).

pub mod sampler;
pub mod schedule;
pub mod unet;

pub use sampler::{Denoiser, Method, Noise, SampleTiming, Sampler, SamplerConfig, StepPlan};
pub use schedule::{ddim_timesteps, Schedule, ScheduleKind};
pub use unet::{UNetCond, UNetDenoiser, Uncond};
