//! DDPM and DDIM update kernels (eps and v objectives, x0 clipping, classifier-free guidance mix).

/// Benchmark cases of this family (see `crate::bench`).
pub fn bench_cases() -> Vec<crate::bench::BenchCase> {
    Vec::new()
}
