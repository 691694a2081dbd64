//! Diffusion schedules and samplers.
