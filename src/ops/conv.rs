//! Conv2d as implicit GEMM (kernel 1/3, stride 1/2, symmetric and SD-VAE asymmetric padding, fused bias/SiLU/residual, virtual concat) and temporal conv1d along frames.

/// Benchmark cases of this family (see `crate::bench`).
pub fn bench_cases() -> Vec<crate::bench::BenchCase> {
    Vec::new()
}
