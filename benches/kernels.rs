//! Criterion view of the same cases `ardup-gpu bench` runs (src/bench registry), so a kernel
//! change can be compared across commits with criterion's statistics.

use ardup_gpu::bench;
use ardup_gpu::gpu::{Gpu, GpuOptions};
use criterion::{criterion_group, criterion_main, Criterion};

fn kernels(c: &mut Criterion) {
    let gpu = Gpu::new(&GpuOptions::from_env()).expect("a wgpu adapter");
    let filter = std::env::var("ARDUP_BENCH_KERNEL").ok();
    let mut group = c.benchmark_group(gpu.info.name.replace(['(', ')', ','], ""));
    group.sample_size(10);
    for case in bench::cases() {
        if filter.as_deref().is_some_and(|f| !case.kernel.contains(f)) {
            continue;
        }
        let prepared = match (case.prepare)(&gpu) {
            Ok(p) => p,
            Err(e) => {
                eprintln!("skipping {} {}: {e}", case.kernel, case.shape);
                continue;
            }
        };
        group.bench_function(format!("{} {}", case.kernel, case.shape), |b| {
            b.iter(|| {
                prepared.exec.run(&gpu).expect("run");
                gpu.wait().expect("wait");
            })
        });
    }
    group.finish();
}

criterion_group!(benches, kernels);
criterion_main!(benches);
