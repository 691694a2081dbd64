//! Group norm (per frame or across a clip, fused SiLU), layer norm (with and without bias), RMS norm.

/// Benchmark cases of this family (see `crate::bench`).
pub fn bench_cases() -> Vec<crate::bench::BenchCase> {
    Vec::new()
}
