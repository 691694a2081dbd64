//! Matmul and batched matmul (transposes, bias, fused activation), tiled and register-blocked, with a per-adapter tile table.

/// Benchmark cases of this family (see `crate::bench`).
pub fn bench_cases() -> Vec<crate::bench::BenchCase> {
    Vec::new()
}
