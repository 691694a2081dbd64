//! Fused flash-style attention: online softmax with f32 state, multi-head layouts, bias, causal mask, text key/value prefix.

/// Benchmark cases of this family (see `crate::bench`).
pub fn bench_cases() -> Vec<crate::bench::BenchCase> {
    Vec::new()
}
