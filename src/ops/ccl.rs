//! Connected-component labelling ([`Ccl`]) by GPU union-find. One op serves two uses: binary
//! masks (`skip_zero`, threshold 0.5) and colour region growing on an image (no background; a
//! pixel joins its neighbour when every channel differs by at most `thresh`), which is how the
//! label pipeline segments flat-coloured objects.

use super::contract::{uniform_struct, Kernel, KernelContract};
use super::{expect_inputs, grid, Bind, Cost, KernelPlan, Op};
use crate::error::{Error, Result};
use crate::gpu::BindingKind::{ReadOnly, ReadWrite};
use crate::gpu::{AdapterClass, BindingKind, Gpu};
use crate::tensor::{DType, HostTensor, TensorDesc};

const SHADER: &str = "ccl";

uniform_struct! {
    struct Params {
        images: u32,
        channels: u32,
        h: u32,
        w: u32,
        thresh: f32,
        skip_zero: u32,
        _pad0: u32,
        _pad1: u32,
    }
}

/// Every pass binds the image, the labels and the union-find parents.
const PASS_BINDINGS: &[BindingKind] = &[ReadOnly, ReadWrite, ReadWrite];
const INIT: Kernel<Params> = Kernel::new(SHADER, "init", PASS_BINDINGS);
const MERGE: Kernel<Params> = Kernel::new(SHADER, "merge", PASS_BINDINGS);
const FLATTEN: Kernel<Params> = Kernel::new(SHADER, "flatten", PASS_BINDINGS);

pub const KERNELS: &[KernelContract] = &[INIT.contract(), MERGE.contract(), FLATTEN.contract()];

/// Input [B, C, H, W]; output u32 labels [B, H, W]: 0 for background, otherwise 1 + the smallest
/// row-major pixel index of the component in its image. 4-connectivity.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Ccl {
    pub thresh: f32,
    pub skip_zero: bool,
}

impl Ccl {
    /// Components of a binary mask (nonzero = foreground).
    pub fn mask() -> Ccl {
        Ccl {
            thresh: 0.5,
            skip_zero: true,
        }
    }
}

fn dims(op: &str, d: &TensorDesc) -> Result<[usize; 4]> {
    if d.rank() != 4 || d.dtype == DType::U32 {
        return Err(Error::shape(
            op,
            format!(
                "expects a float image [B, C, H, W], found {} {:?}",
                d.dtype.name(),
                d.shape
            ),
        ));
    }
    Ok([d.shape[0], d.shape[1], d.shape[2], d.shape[3]])
}

impl Op for Ccl {
    fn name(&self) -> &'static str {
        "ccl"
    }

    fn infer(&self, inputs: &[TensorDesc]) -> Result<Vec<TensorDesc>> {
        expect_inputs(self.name(), inputs, 1)?;
        let [b, _, h, w] = dims(self.name(), &inputs[0])?;
        if b * h * w >= u32::MAX as usize {
            return Err(Error::shape(
                self.name(),
                format!("{b}x{h}x{w} pixels do not fit u32 labels"),
            ));
        }
        Ok(vec![TensorDesc::new([b, h, w], DType::U32)])
    }

    fn plan(&self, gpu: &Gpu, inputs: &[TensorDesc], outputs: &[TensorDesc]) -> Result<KernelPlan> {
        let [b, c, h, w] = dims(self.name(), &inputs[0])?;
        let n = outputs[0].numel();
        let params = Params {
            images: b as u32,
            channels: c as u32,
            h: h as u32,
            w: w as u32,
            thresh: self.thresh,
            skip_zero: self.skip_zero as u32,
            _pad0: 0,
            _pad1: 0,
        };
        let wg: u32 = match gpu.class {
            AdapterClass::Lavapipe => 64,
            _ => 256,
        };
        let dispatch = |kernel: Kernel<Params>| {
            kernel
                .dispatch(inputs[0].dtype, &params)
                .constant("WG", wg as f64)
                .bind(Bind::input(0))
                .bind(Bind::output(0))
                .bind(Bind::scratch(0))
                .workgroups(grid(gpu, n.div_ceil(wg as usize) as u64))
                .label(kernel.entry)
        };
        Ok(KernelPlan {
            scratch: vec![4 * n as u64],
            dispatches: vec![dispatch(INIT), dispatch(MERGE), dispatch(FLATTEN)],
            ..KernelPlan::default()
        })
    }

    fn cpu(&self, inputs: &[&HostTensor]) -> Result<Vec<HostTensor>> {
        let x = inputs[0];
        let [b, c, h, w] = dims(self.name(), &x.desc(DType::F32))?;
        let mut data = Vec::with_capacity(b * h * w);
        for k in 0..b {
            let img = &x.data[k * c * h * w..(k + 1) * c * h * w];
            data.extend(
                label_cpu(img, c, h, w, self.thresh, self.skip_zero)
                    .into_iter()
                    .map(|l| l as f32),
            );
        }
        Ok(vec![HostTensor {
            shape: vec![b, h, w],
            data,
        }])
    }

    fn cost(&self, inputs: &[TensorDesc], outputs: &[TensorDesc]) -> Cost {
        Cost {
            flops: (outputs[0].numel() * inputs[0].shape[1] * 4) as f64,
            ..Cost::memory(inputs, outputs)
        }
    }
}

/// CPU reference: breadth-first flood fill from each unlabelled pixel in row-major order, so the
/// first pixel reached is the component's smallest index.
pub fn label_cpu(
    img: &[f32],
    c: usize,
    h: usize,
    w: usize,
    thresh: f32,
    skip_zero: bool,
) -> Vec<u32> {
    let hw = h * w;
    let fg = |i: usize| !skip_zero || (0..c).any(|k| img[k * hw + i] != 0.0);
    let joined = |a: usize, b: usize| {
        fg(a) && fg(b) && (0..c).all(|k| (img[k * hw + a] - img[k * hw + b]).abs() <= thresh)
    };
    let mut labels = vec![0u32; hw];
    let mut queue = std::collections::VecDeque::new();
    for start in 0..hw {
        if labels[start] != 0 || !fg(start) {
            continue;
        }
        let id = start as u32 + 1;
        labels[start] = id;
        queue.push_back(start);
        while let Some(i) = queue.pop_front() {
            let (x, y) = (i % w, i / w);
            let mut nb = [usize::MAX; 4];
            if x > 0 {
                nb[0] = i - 1;
            }
            if x + 1 < w {
                nb[1] = i + 1;
            }
            if y > 0 {
                nb[2] = i - w;
            }
            if y + 1 < h {
                nb[3] = i + w;
            }
            for j in nb.into_iter().filter(|&j| j != usize::MAX) {
                if labels[j] == 0 && joined(i, j) {
                    labels[j] = id;
                    queue.push_back(j);
                }
            }
        }
    }
    labels
}
