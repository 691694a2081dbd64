//! Data-movement and small model ops: upsample, concat, slice, permute, cast, embedding gather, token mean, timestep embedding, scale-shift.

/// Benchmark cases of this family (see `crate::bench`).
pub fn bench_cases() -> Vec<crate::bench::BenchCase> {
    Vec::new()
}
