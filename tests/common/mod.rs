//! Shared test helpers: one device per test binary, and tolerance checks that report where and
//! by how much a kernel differs from its CPU reference.
#![allow(dead_code)]

use std::ops::Deref;
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use ardup_gpu::eval::episodes::{ScenePlanner, StepPlan};
use ardup_gpu::gpu::{Gpu, GpuOptions};
use ardup_gpu::graph::run_op;
use ardup_gpu::ops::{self, Op};
use ardup_gpu::pipeline::batch::SceneInput;
use ardup_gpu::sim::env::{Action, Env};
use ardup_gpu::tensor::{DType, HostTensor, Tensor};

/// The test device: whatever `Gpu::new` picks (lavapipe in CI), one per test binary because
/// device creation costs ~100 ms on lavapipe and tests run in parallel.
pub fn gpu() -> &'static Gpu {
    static GPU: OnceLock<Gpu> = OnceLock::new();
    GPU.get_or_init(|| Gpu::new(&GpuOptions::from_env()).expect("a wgpu adapter (CI: lavapipe)"))
}

/// Storage dtypes this device can test.
pub fn dtypes() -> Vec<DType> {
    if gpu().supports_f16() {
        vec![DType::F32, DType::F16]
    } else {
        vec![DType::F32]
    }
}

/// Asserts |gpu - cpu| <= atol + rtol * |cpu| elementwise.
pub fn assert_close(got: &HostTensor, want: &HostTensor, atol: f32, rtol: f32, ctx: &str) {
    assert_eq!(got.shape, want.shape, "{ctx}: shape");
    let mut worst = (0.0f32, 0usize);
    for (i, (g, w)) in got.data.iter().zip(&want.data).enumerate() {
        let excess = if g.is_nan() || w.is_nan() {
            if g.is_nan() && w.is_nan() {
                0.0
            } else {
                f32::INFINITY
            }
        } else {
            (g - w).abs() - (atol + rtol * w.abs())
        };
        if excess > worst.0 {
            worst = (excess, i);
        }
    }
    let i = worst.1;
    assert!(
        worst.0 <= 0.0,
        "{ctx}: element {i} got {} want {} (atol {atol}, rtol {rtol})",
        got.data[i],
        want.data[i]
    );
}

/// Runs `op` on the GPU and its CPU reference on the same (dtype-rounded) inputs, and checks
/// every output within tolerance.
pub fn check_op(
    op: impl Op + Clone + 'static,
    inputs: &[HostTensor],
    dtype: DType,
    atol: f32,
    rtol: f32,
    ctx: &str,
) {
    let g = gpu();
    let rounded: Vec<HostTensor> = inputs.iter().map(|h| h.rounded(dtype)).collect();
    let tensors: Vec<Tensor> = inputs
        .iter()
        .map(|h| Tensor::upload(g, h, dtype).expect("upload"))
        .collect();
    let refs: Vec<&Tensor> = tensors.iter().collect();
    let outs = run_op(g, op.clone(), &refs).unwrap_or_else(|e| panic!("{ctx}: {e}"));
    let host_refs: Vec<&HostTensor> = rounded.iter().collect();
    let want = ops::run_cpu(&op, &host_refs).unwrap_or_else(|e| panic!("{ctx}: cpu: {e}"));
    assert_eq!(outs.len(), want.len(), "{ctx}: output count");
    for (k, (o, w)) in outs.iter().zip(&want).enumerate() {
        let got = o.download(g).expect("download");
        assert_close(
            &got,
            w,
            atol,
            rtol,
            &format!("{ctx} [{} output {k}]", dtype.name()),
        );
    }
}

/// Small deterministic generator for random shapes in tests.
pub struct Rng(u64);

impl Rng {
    pub fn new(seed: u64) -> Self {
        Rng(seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1)
    }

    pub fn next_u64(&mut self) -> u64 {
        self.0 ^= self.0 << 13;
        self.0 ^= self.0 >> 7;
        self.0 ^= self.0 << 17;
        self.0
    }

    /// Uniform in lo..=hi.
    pub fn range(&mut self, lo: usize, hi: usize) -> usize {
        lo + (self.next_u64() % (hi - lo + 1) as u64) as usize
    }
}

/// A path under the system temp folder, named by test binary process and `name`, removed when
/// the test ends (pass or fail), so test runs leave nothing behind.
pub struct Scratch(PathBuf);

impl Scratch {
    fn path_for(name: &str) -> PathBuf {
        std::env::temp_dir().join(format!("ardup-test-{}-{name}", std::process::id()))
    }

    /// An empty folder.
    pub fn dir(name: &str) -> Scratch {
        let d = Scratch::path_for(name);
        let _ = std::fs::remove_dir_all(&d);
        std::fs::create_dir_all(&d).expect("scratch folder");
        Scratch(d)
    }

    /// A file path (nothing created).
    pub fn file(name: &str) -> Scratch {
        let f = Scratch::path_for(name);
        let _ = std::fs::remove_file(&f);
        Scratch(f)
    }
}

impl Deref for Scratch {
    type Target = Path;
    fn deref(&self) -> &Path {
        &self.0
    }
}

impl AsRef<Path> for Scratch {
    fn as_ref(&self) -> &Path {
        &self.0
    }
}

impl Drop for Scratch {
    fn drop(&mut self) {
        if self.0.is_dir() {
            let _ = std::fs::remove_dir_all(&self.0);
        } else {
            let _ = std::fs::remove_file(&self.0);
        }
    }
}

/// Plans the same six actions for every scene: a planner that ignores what it sees (a broken
/// planner, or the "no plan at all" floor of a quality check).
pub struct ConstantPlanner {
    pub action: Action,
    pub batch: usize,
}

impl ScenePlanner for ConstantPlanner {
    fn batch(&self) -> usize {
        self.batch
    }
    fn plan_scenes(
        &mut self,
        scenes: &[SceneInput],
        _: &[&Env],
    ) -> ardup_gpu::Result<Vec<StepPlan>> {
        Ok(scenes
            .iter()
            .map(|_| StepPlan {
                actions: vec![self.action; 6],
                plan: None,
            })
            .collect())
    }
}

/// Waits (up to 120 s, failing if the child exits first) until `ready()` holds, sends the child
/// SIGTERM, and returns its exit code and stderr (the child must have been spawned with stderr
/// piped).
pub fn sigterm_when(
    mut child: std::process::Child,
    what: &str,
    ready: impl Fn() -> bool,
) -> (Option<i32>, String) {
    let t = std::time::Instant::now();
    while !ready() {
        assert!(
            t.elapsed().as_secs() < 120 && child.try_wait().unwrap().is_none(),
            "the child never got to: {what}"
        );
        std::thread::sleep(std::time::Duration::from_millis(10));
    }
    let killed = std::process::Command::new("kill")
        .args(["-TERM", &child.id().to_string()])
        .status()
        .unwrap();
    assert!(killed.success());
    let done = child.wait_with_output().unwrap();
    (
        done.status.code(),
        String::from_utf8_lossy(&done.stderr).into_owned(),
    )
}
