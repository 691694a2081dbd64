//! Counter-based Gaussian noise (Philox 4x32-10) keyed by seed and offset.
//!
//! Stream mapping (the contract a later run relies on to reproduce or continue a stream):
//! - key = (seed low 32 bits, seed high 32 bits);
//! - stream element `e` (a u64) is word `e % 4` of
//!   `philox4x32_10(counter = [b_lo, b_hi, offset_lo, offset_hi], key)` with `b = e / 4`;
//! - output element `i` of an op is stream element `start + i`;
//! - normals: block words (w0, w1) give elements 4b, 4b+1 as r cos θ, r sin θ with
//!   r = sqrt(-2 ln u(w0)), θ = 2π (u(w1) - 1/2), and (w2, w3) give 4b+2, 4b+3 alike, where
//!   u(w) = (2 (w >> 9) + 1) 2^-24 is exact in f32 and lies strictly inside (0, 1).
//!
//! So the same (seed, offset, start) gives the same bits on an adapter; a stream of n elements
//! is continued by `start = n`; and different offsets index disjoint counter spaces (the offset
//! is the counter's upper half), so one offset per sampler step gives independent noise with no
//! upload. Raw words are exposed by [`RandomBits`], which tests compare bit for bit.

use bytemuck::Zeroable;

use super::contract::{uniform_struct, Kernel, KernelContract};
use super::{expect_inputs, grid, Bind, Cost, Dispatch, KernelPlan, Op};
use crate::error::{Error, Result};
use crate::gpu::BindingKind::ReadWrite;
use crate::gpu::{AdapterClass, Gpu};
use crate::tensor::{DType, HostTensor, TensorDesc};

const SHADER: &str = "random";

const PHILOX_M0: u32 = 0xD251_1F53;
const PHILOX_M1: u32 = 0xCD9E_8D57;
const PHILOX_W0: u32 = 0x9E37_79B9;
const PHILOX_W1: u32 = 0xBB67_AE85;

/// Philox 4x32 with 10 rounds (Salmon et al., SC'11), the CPU reference of the kernel.
pub fn philox4x32_10(counter: [u32; 4], key: [u32; 2]) -> [u32; 4] {
    let mut c = counter;
    let mut k = key;
    for _ in 0..10 {
        let p0 = PHILOX_M0 as u64 * c[0] as u64;
        let p1 = PHILOX_M1 as u64 * c[2] as u64;
        let (hi0, lo0) = ((p0 >> 32) as u32, p0 as u32);
        let (hi1, lo1) = ((p1 >> 32) as u32, p1 as u32);
        c = [hi1 ^ c[1] ^ k[0], lo1, hi0 ^ c[3] ^ k[1], lo0];
        k = [k[0].wrapping_add(PHILOX_W0), k[1].wrapping_add(PHILOX_W1)];
    }
    c
}

fn split(v: u64) -> [u32; 2] {
    [v as u32, (v >> 32) as u32]
}

/// The Philox block holding stream element `4 * block ..`.
pub fn stream_block(seed: u64, offset: u64, block: u64) -> [u32; 4] {
    let [b0, b1] = split(block);
    let [o0, o1] = split(offset);
    philox4x32_10([b0, b1, o0, o1], split(seed))
}

/// Stream elements `start .. start + n` as raw words.
pub fn stream_words(seed: u64, offset: u64, start: u64, n: usize) -> Vec<u32> {
    map_stream(seed, offset, start, n, |w| w)
}

/// Stream elements `start .. start + n` as standard normals (f32 Box-Muller).
pub fn stream_normals(seed: u64, offset: u64, start: u64, n: usize) -> Vec<f32> {
    map_stream(seed, offset, start, n, box_muller)
}

fn map_stream<T: Copy>(
    seed: u64,
    offset: u64,
    start: u64,
    n: usize,
    f: impl Fn([u32; 4]) -> [T; 4],
) -> Vec<T> {
    let mut out = Vec::with_capacity(n);
    let mut cached: Option<(u64, [T; 4])> = None;
    for e in start..start + n as u64 {
        let b = e / 4;
        let vals = match cached {
            Some((cb, v)) if cb == b => v,
            _ => {
                let v = f(stream_block(seed, offset, b));
                cached = Some((b, v));
                v
            }
        };
        out.push(vals[(e % 4) as usize]);
    }
    out
}

fn unit_open(w: u32) -> f32 {
    (((w >> 9) << 1) | 1) as f32 * (1.0 / (1u32 << 24) as f32)
}

/// Four normals from one Philox block, as the kernel computes them.
pub fn box_muller(w: [u32; 4]) -> [f32; 4] {
    let r = |u: u32| (-2.0 * unit_open(u).ln()).sqrt();
    let theta = |u: u32| (unit_open(u) - 0.5) * std::f32::consts::TAU;
    let (r0, t0) = (r(w[0]), theta(w[1]));
    let (r1, t1) = (r(w[2]), theta(w[3]));
    [r0 * t0.cos(), r0 * t0.sin(), r1 * t1.cos(), r1 * t1.sin()]
}

uniform_struct! {
    struct Params {
        n: u32,
        out_base: u32,
        block_lo: u32,
        block_hi: u32,
        lane: u32,
        _pad0: u32,
        key: [u32; 2],
        offset: [u32; 2],
        _pad1: [u32; 2],
    }
}

/// Each kernel writes its run of the output, the only binding.
const NORMAL4: Kernel<Params> = Kernel::new(SHADER, "normal4", &[ReadWrite]);
const NORMAL: Kernel<Params> = Kernel::new(SHADER, "normal", &[ReadWrite]);
const RAW4: Kernel<Params> = Kernel::new(SHADER, "raw4", &[ReadWrite]);
const RAW: Kernel<Params> = Kernel::new(SHADER, "raw", &[ReadWrite]);

pub const KERNELS: &[KernelContract] = &[
    NORMAL4.contract(),
    NORMAL.contract(),
    RAW4.contract(),
    RAW.contract(),
];

/// Workgroup size of the elementwise kernels of this file and `sampler`: one block (or vec4) per
/// invocation, no shared memory, so the size only trades scheduling overhead against tail waste.
pub(crate) fn workgroup_size(gpu: &Gpu) -> u32 {
    let wanted = match gpu.class {
        // llvmpipe runs a workgroup as a loop on one core: larger groups amortise its setup.
        AdapterClass::Lavapipe => 256,
        _ => 128,
    };
    wanted
        .min(gpu.limits.max_compute_invocations_per_workgroup)
        .min(gpu.limits.max_compute_workgroup_size_x)
        .max(1)
}

/// Splits `n` elements of `elem_bytes` each into runs that fit one storage binding: each run
/// but the last is a whole number of `max_binding` bytes rounded down to `align` (and 16, so
/// runs stay vec4-aligned). Returns (first element, count) pairs.
pub fn binding_chunks(
    n: usize,
    elem_bytes: usize,
    max_binding: u64,
    align: u64,
) -> Vec<(usize, usize)> {
    let step = align.max(16);
    let chunk_bytes = (max_binding / step * step).max(step);
    let chunk = (chunk_bytes / elem_bytes as u64) as usize;
    if n <= chunk {
        return vec![(0, n)];
    }
    (0..n)
        .step_by(chunk)
        .map(|f| (f, chunk.min(n - f)))
        .collect()
}

/// Byte range of chunk (first, count) of a tensor of `n` elements, or none when one chunk
/// covers it all (then the executor binds the whole tensor). The last range ends at the
/// tensor's 16-byte padded size, which its buffer always has.
pub(crate) fn chunk_range(
    chunks: &[(usize, usize)],
    (first, count): (usize, usize),
    n: usize,
    elem_bytes: usize,
) -> Option<(u64, u64)> {
    if chunks.len() == 1 {
        return None;
    }
    let pad16 = |b: usize| (b.max(16).div_ceil(16) * 16) as u64;
    let off = (first * elem_bytes) as u64;
    let end = pad16((first + count) * elem_bytes).min(pad16(n * elem_bytes));
    Some((off, end - off))
}

/// Where a stream run starts and which kernels write it.
#[derive(Debug, Clone, Copy)]
struct StreamPlan {
    seed: u64,
    offset: u64,
    start: u64,
    /// Writes whole Philox blocks from a block boundary.
    kernel4: Kernel<Params>,
    /// Writes single elements from any stream position.
    kernel1: Kernel<Params>,
    dtype: DType,
}

impl StreamPlan {
    fn dispatch(
        &self,
        gpu: &Gpu,
        kernel: Kernel<Params>,
        n: usize,
        out_base: usize,
        pos: u64,
    ) -> Dispatch {
        let wg = workgroup_size(gpu);
        let lane = (pos % 4) as u32;
        let [block_lo, block_hi] = split(pos / 4);
        let params = Params {
            n: n as u32,
            out_base: out_base as u32,
            block_lo,
            block_hi,
            lane,
            key: split(self.seed),
            offset: split(self.offset),
            ..Zeroable::zeroed()
        };
        let blocks = (lane as usize + n).div_ceil(4) as u64;
        kernel
            .dispatch(self.dtype, &params)
            .constant("WG", wg as f64)
            .workgroups(grid(gpu, blocks.div_ceil(wg as u64)))
    }

    /// Dispatches for output elements `first .. first + count`, bound through `bind`.
    fn run(&self, gpu: &Gpu, first: usize, count: usize, bind: &Bind) -> Vec<Dispatch> {
        let pos = self.start + first as u64;
        let mut out = Vec::new();
        if !pos.is_multiple_of(4) {
            out.push(
                self.dispatch(gpu, self.kernel1, count, 0, pos)
                    .bind(bind.clone()),
            );
            return out;
        }
        let whole = count / 4 * 4;
        if whole > 0 {
            out.push(
                self.dispatch(gpu, self.kernel4, whole, 0, pos)
                    .bind(bind.clone()),
            );
        }
        if count > whole {
            let d = self.dispatch(gpu, self.kernel1, count - whole, whole, pos + whole as u64);
            out.push(d.bind(bind.clone()).label("tail"));
        }
        out
    }

    fn plan(&self, gpu: &Gpu, out: &TensorDesc) -> KernelPlan {
        let n = out.numel();
        let es = out.dtype.size();
        let chunks = binding_chunks(
            n,
            es,
            gpu.limits.max_storage_buffer_binding_size,
            gpu.limits.min_storage_buffer_offset_alignment as u64,
        );
        let mut dispatches = Vec::new();
        for &c in &chunks {
            let mut bind = Bind::output(0);
            if let Some((o, s)) = chunk_range(&chunks, c, n, es) {
                bind = bind.range(o, s);
            }
            dispatches.extend(self.run(gpu, c.0, c.1, &bind));
        }
        KernelPlan {
            dispatches,
            ..KernelPlan::default()
        }
    }
}

fn check_no_inputs(op: &str, inputs: &[TensorDesc]) -> Result<()> {
    expect_inputs(op, inputs, 0)
}

fn check_len(op: &str, shape: &[usize], start: u64) -> Result<()> {
    let n: usize = shape.iter().product();
    if n as u64 > u32::MAX as u64 / 2 || start.checked_add(n as u64).is_none() {
        return Err(Error::shape(
            op,
            format!(
                "expected at most 2^31 elements within the u64 stream, got {shape:?} from {start}"
            ),
        ));
    }
    Ok(())
}

/// Standard normal noise of `shape`, element i = stream element `start + i` of (seed, offset).
#[derive(Debug, Clone, PartialEq)]
pub struct RandomNormal {
    pub shape: Vec<usize>,
    pub dtype: DType,
    pub seed: u64,
    pub offset: u64,
    /// First stream element; `n` continues a stream whose first `n` elements were drawn.
    pub start: u64,
}

impl RandomNormal {
    pub fn new(shape: impl Into<Vec<usize>>, dtype: DType, seed: u64, offset: u64) -> Self {
        RandomNormal {
            shape: shape.into(),
            dtype,
            seed,
            offset,
            start: 0,
        }
    }

    fn stream(&self) -> StreamPlan {
        StreamPlan {
            seed: self.seed,
            offset: self.offset,
            start: self.start,
            kernel4: NORMAL4,
            kernel1: NORMAL,
            dtype: self.dtype,
        }
    }
}

impl Op for RandomNormal {
    fn name(&self) -> &'static str {
        "random_normal"
    }

    fn infer(&self, inputs: &[TensorDesc]) -> Result<Vec<TensorDesc>> {
        check_no_inputs(self.name(), inputs)?;
        check_len(self.name(), &self.shape, self.start)?;
        if self.dtype == DType::U32 {
            return Err(Error::shape(
                self.name(),
                "expected f32 or f16 storage, found u32 (use RandomBits for raw words)",
            ));
        }
        Ok(vec![TensorDesc::new(self.shape.clone(), self.dtype)])
    }

    fn plan(&self, gpu: &Gpu, _: &[TensorDesc], outputs: &[TensorDesc]) -> Result<KernelPlan> {
        Ok(self.stream().plan(gpu, &outputs[0]))
    }

    fn cpu(&self, _: &[&HostTensor]) -> Result<Vec<HostTensor>> {
        let n = self.shape.iter().product();
        let data = stream_normals(self.seed, self.offset, self.start, n);
        Ok(vec![HostTensor::new(self.shape.clone(), data)?])
    }

    fn cost(&self, inputs: &[TensorDesc], outputs: &[TensorDesc]) -> Cost {
        // Integer Philox work is not counted as flops; the figure of merit is bytes written.
        Cost::memory(inputs, outputs)
    }
}

/// The raw Philox words of a stream as u32 (host copies are f32, exact only below 2^24: read
/// the buffer's bytes to compare bits).
#[derive(Debug, Clone, PartialEq)]
pub struct RandomBits {
    pub shape: Vec<usize>,
    pub seed: u64,
    pub offset: u64,
    pub start: u64,
}

impl Op for RandomBits {
    fn name(&self) -> &'static str {
        "random_bits"
    }

    fn infer(&self, inputs: &[TensorDesc]) -> Result<Vec<TensorDesc>> {
        check_no_inputs(self.name(), inputs)?;
        check_len(self.name(), &self.shape, self.start)?;
        Ok(vec![TensorDesc::new(self.shape.clone(), DType::U32)])
    }

    fn plan(&self, gpu: &Gpu, _: &[TensorDesc], outputs: &[TensorDesc]) -> Result<KernelPlan> {
        let stream = StreamPlan {
            seed: self.seed,
            offset: self.offset,
            start: self.start,
            kernel4: RAW4,
            kernel1: RAW,
            dtype: DType::U32,
        };
        Ok(stream.plan(gpu, &outputs[0]))
    }

    fn cpu(&self, _: &[&HostTensor]) -> Result<Vec<HostTensor>> {
        let n = self.shape.iter().product();
        let words = stream_words(self.seed, self.offset, self.start, n);
        let data = words.into_iter().map(|w| w as f32).collect();
        Ok(vec![HostTensor::new(self.shape.clone(), data)?])
    }
}
