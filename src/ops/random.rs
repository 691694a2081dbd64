//! Counter-based Gaussian noise (Philox 4x32-10) keyed by seed and offset.

/// Benchmark cases of this family (see `crate::bench`).
pub fn bench_cases() -> Vec<crate::bench::BenchCase> {
    Vec::new()
}
