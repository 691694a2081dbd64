//! Tensors: a GPU buffer view with shape and dtype ([`Tensor`]) and a host-side f32 mirror
//! ([`HostTensor`]) used for upload, download and the CPU reference kernels.
//!
//! Storage dtypes are f32 and f16; kernels always compute in f32 (f16 is storage only). Views are
//! contiguous; `reshape` is free. Permutes are absorbed by the consumer where it can take them
//! (matmul transposes, attention head layouts) and otherwise run the `permute` kernel.

use std::sync::Arc;

use crate::error::{Error, Result};
use crate::gpu::Gpu;

pub use crate::dtype::DType;

/// Shape and dtype of a tensor, without storage. This is what shape inference works on.
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub struct TensorDesc {
    pub shape: Vec<usize>,
    pub dtype: DType,
}

impl TensorDesc {
    pub fn new(shape: impl Into<Vec<usize>>, dtype: DType) -> Self {
        TensorDesc {
            shape: shape.into(),
            dtype,
        }
    }

    pub fn f32(shape: impl Into<Vec<usize>>) -> Self {
        Self::new(shape, DType::F32)
    }

    pub fn numel(&self) -> usize {
        self.shape.iter().product()
    }

    pub fn rank(&self) -> usize {
        self.shape.len()
    }

    /// Bytes of the tensor's data.
    pub fn bytes(&self) -> u64 {
        (self.numel() * self.dtype.size()) as u64
    }

    /// Bytes of a buffer holding it: rounded up to 16 so vec4 loads of the tail stay in bounds.
    pub fn buffer_bytes(&self) -> u64 {
        self.bytes().max(16).div_ceil(16) * 16
    }

    /// Size of dimension `d`, counting negative `d` from the end (-1 = last).
    pub fn dim(&self, d: isize) -> usize {
        let r = self.rank() as isize;
        let i = if d < 0 { r + d } else { d };
        if i < 0 || i >= r {
            return 1;
        }
        self.shape[i as usize]
    }

    pub fn with_shape(&self, shape: impl Into<Vec<usize>>) -> Self {
        TensorDesc::new(shape, self.dtype)
    }
}

impl std::fmt::Display for TensorDesc {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{:?} {}", self.shape, self.dtype.name())
    }
}

/// A host tensor in f32, row-major. The CPU references read and write these.
#[derive(Debug, Clone, PartialEq)]
pub struct HostTensor {
    pub shape: Vec<usize>,
    pub data: Vec<f32>,
}

impl HostTensor {
    pub fn new(shape: impl Into<Vec<usize>>, data: Vec<f32>) -> Result<Self> {
        let shape = shape.into();
        let n: usize = shape.iter().product();
        if n != data.len() {
            return Err(Error::Invalid(format!(
                "host tensor of shape {shape:?} needs {n} values, got {}",
                data.len()
            )));
        }
        Ok(HostTensor { shape, data })
    }

    /// Refuses NaN and infinite values: the check at every boundary that reads a tensor in or
    /// gives one out as an answer. `what` names the tensor (file and key, or stage and output)
    /// and is only built when the check fails.
    pub fn ensure_finite(&self, what: impl FnOnce() -> String) -> Result<()> {
        let Some(first) = self.data.iter().position(|v| !v.is_finite()) else {
            return Ok(());
        };
        Err(Error::NotFinite {
            what: what(),
            count: self.data.iter().filter(|v| !v.is_finite()).count(),
            total: self.data.len(),
            first,
            value: self.data[first],
        })
    }

    pub fn zeros(shape: impl Into<Vec<usize>>) -> Self {
        let shape = shape.into();
        let n = shape.iter().product();
        HostTensor {
            shape,
            data: vec![0.0; n],
        }
    }

    pub fn from_fn(shape: impl Into<Vec<usize>>, f: impl FnMut(usize) -> f32) -> Self {
        let shape = shape.into();
        let n: usize = shape.iter().product();
        HostTensor {
            shape,
            data: (0..n).map(f).collect(),
        }
    }

    /// Deterministic uniform values in [-scale, scale) from a small xorshift generator; for tests
    /// and benchmarks, where pulling in a RNG crate buys nothing.
    pub fn random(shape: impl Into<Vec<usize>>, seed: u64, scale: f32) -> Self {
        let mut state = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
        Self::from_fn(shape, |_| {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            let unit = (state >> 40) as f32 / (1u64 << 24) as f32;
            (unit * 2.0 - 1.0) * scale
        })
    }

    pub fn numel(&self) -> usize {
        self.data.len()
    }

    pub fn desc(&self, dtype: DType) -> TensorDesc {
        TensorDesc::new(self.shape.clone(), dtype)
    }

    pub fn reshape(mut self, shape: impl Into<Vec<usize>>) -> Result<Self> {
        let shape = shape.into();
        if shape.iter().product::<usize>() != self.numel() {
            return Err(Error::Invalid(format!(
                "cannot reshape {:?} to {shape:?}",
                self.shape
            )));
        }
        self.shape = shape;
        Ok(self)
    }

    /// Values rounded through the storage dtype, as the GPU will see them after upload.
    pub fn rounded(&self, dtype: DType) -> HostTensor {
        match dtype {
            DType::F32 => self.clone(),
            DType::U32 => HostTensor {
                shape: self.shape.clone(),
                data: self.data.iter().map(|&v| v.round().max(0.0)).collect(),
            },
            DType::F16 => HostTensor {
                shape: self.shape.clone(),
                data: self
                    .data
                    .iter()
                    .map(|&v| half::f16::from_f32(v).to_f32())
                    .collect(),
            },
        }
    }

    /// Bytes in the given storage dtype, padded to `TensorDesc::buffer_bytes`.
    pub fn to_bytes(&self, dtype: DType) -> Vec<u8> {
        let mut bytes = match dtype {
            DType::F32 => bytemuck::cast_slice(&self.data).to_vec(),
            DType::U32 => {
                let ints: Vec<u32> = self
                    .data
                    .iter()
                    .map(|&v| v.round().max(0.0) as u32)
                    .collect();
                bytemuck::cast_slice(&ints).to_vec()
            }
            DType::F16 => {
                let halves: Vec<half::f16> =
                    self.data.iter().map(|&v| half::f16::from_f32(v)).collect();
                bytemuck::cast_slice(&halves).to_vec()
            }
        };
        bytes.resize(self.desc(dtype).buffer_bytes() as usize, 0);
        bytes
    }

    pub fn from_bytes(shape: Vec<usize>, dtype: DType, bytes: &[u8]) -> Result<Self> {
        let n: usize = shape.iter().product();
        let need = n * dtype.size();
        if bytes.len() < need {
            return Err(Error::Readback(format!(
                "expected {need} bytes for {shape:?} {}, got {}",
                dtype.name(),
                bytes.len()
            )));
        }
        let data = match dtype {
            DType::F32 => bytemuck::pod_collect_to_vec::<u8, f32>(&bytes[..need]),
            DType::U32 => bytemuck::pod_collect_to_vec::<u8, u32>(&bytes[..need])
                .into_iter()
                .map(|v| v as f32)
                .collect(),
            DType::F16 => bytemuck::pod_collect_to_vec::<u8, half::f16>(&bytes[..need])
                .into_iter()
                .map(f32::from)
                .collect(),
        };
        HostTensor::new(shape, data)
    }

    /// Largest absolute difference to `other`, and the index where it occurs.
    pub fn max_abs_diff(&self, other: &HostTensor) -> (f32, usize) {
        let mut worst = (0.0f32, 0usize);
        for (i, (a, b)) in self.data.iter().zip(&other.data).enumerate() {
            let d = if a.is_nan() != b.is_nan() {
                f32::INFINITY
            } else {
                (a - b).abs()
            };
            if d > worst.0 {
                worst = (d, i);
            }
        }
        worst
    }
}

/// A tensor on the GPU: a (shared) buffer, a byte offset into it, shape and dtype.
#[derive(Debug, Clone)]
pub struct Tensor {
    pub(crate) buffer: Arc<wgpu::Buffer>,
    pub(crate) offset: u64,
    pub desc: TensorDesc,
}

impl Tensor {
    pub fn from_buffer(buffer: Arc<wgpu::Buffer>, offset: u64, desc: TensorDesc) -> Self {
        Tensor {
            buffer,
            offset,
            desc,
        }
    }

    /// Allocates a zero-filled tensor.
    pub fn zeros(gpu: &Gpu, desc: TensorDesc) -> Result<Tensor> {
        gpu.check_buffer_size(&format!("{desc}"), desc.buffer_bytes())?;
        let buffer = gpu.create_storage_buffer(desc.buffer_bytes(), "tensor");
        Ok(Tensor::from_buffer(Arc::new(buffer), 0, desc))
    }

    pub fn upload(gpu: &Gpu, host: &HostTensor, dtype: DType) -> Result<Tensor> {
        let desc = host.desc(dtype);
        gpu.check_buffer_size(&format!("{desc}"), desc.buffer_bytes())?;
        let buffer = gpu.create_storage_buffer_init(&host.to_bytes(dtype), "tensor");
        Ok(Tensor::from_buffer(Arc::new(buffer), 0, desc))
    }

    /// Copies the tensor back to the host (submits pending work and waits).
    pub fn download(&self, gpu: &Gpu) -> Result<HostTensor> {
        let bytes = gpu.read_buffer(&self.buffer, self.offset, self.desc.bytes())?;
        HostTensor::from_bytes(self.desc.shape.clone(), self.desc.dtype, &bytes)
    }

    pub fn shape(&self) -> &[usize] {
        &self.desc.shape
    }

    pub fn dtype(&self) -> DType {
        self.desc.dtype
    }

    pub fn numel(&self) -> usize {
        self.desc.numel()
    }

    /// Free reshape: same storage, new shape.
    pub fn reshape(&self, shape: impl Into<Vec<usize>>) -> Result<Tensor> {
        let shape = shape.into();
        if shape.iter().product::<usize>() != self.numel() {
            return Err(Error::Invalid(format!(
                "cannot reshape {:?} to {shape:?}",
                self.desc.shape
            )));
        }
        Ok(Tensor {
            buffer: self.buffer.clone(),
            offset: self.offset,
            desc: TensorDesc::new(shape, self.desc.dtype),
        })
    }

    pub fn buffer(&self) -> &wgpu::Buffer {
        &self.buffer
    }

    pub fn offset(&self) -> u64 {
        self.offset
    }
}
