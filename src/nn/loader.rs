//! The one weight loader: reads PyTorch tensors by state_dict key, checks each against the shape
//! the layer expects, and uploads them (re-tiled by the layer) in the model's storage dtype.
//!
//! Problems are collected, not returned at once: a missing or misshapen tensor gets a zero
//! stand-in so loading goes on, and [`Loader::finish`] turns every missing, misshapen and (for
//! a weight file) unused key into one error, so a user fixing a converted checkpoint sees the
//! whole list at once.

use std::cell::RefCell;
use std::collections::BTreeSet;

use crate::error::{Error, Result};
use crate::gpu::Gpu;
use crate::tensor::{DType, HostTensor, Tensor};
use crate::weights::{convertible, Tensors, WeightFile};

/// A layer's tensor as its [`Loader`] left it: a device loader uploads at load, a host loader
/// keeps the tensor as read, for layers whose forward slices it to the channel chunks of each
/// graph and uploads the slices through the context's [`super::Chunking`].
#[derive(Clone)]
pub(crate) enum Param {
    /// Uploaded in the storage dtype, in the layout the layer's kernels read.
    Device(Tensor),
    /// As read (f32, PyTorch layout).
    Host(HostTensor),
}

impl Param {
    /// The uploaded tensor; an error naming `what` for one kept on the host.
    pub fn device(&self, what: &str) -> Result<&Tensor> {
        match self {
            Param::Device(t) => Ok(t),
            Param::Host(_) => Err(Error::Graph(format!(
                "`{what}`: weights kept on the host (a host loader's) feed chunked forwards only"
            ))),
        }
    }

    /// The host tensor; an error naming `what` for one uploaded at load.
    pub fn host(&self, what: &str) -> Result<&HostTensor> {
        match self {
            Param::Host(t) => Ok(t),
            Param::Device(_) => Err(Self::uploaded(what)),
        }
    }

    pub fn host_mut(&mut self, what: &str) -> Result<&mut HostTensor> {
        match self {
            Param::Host(t) => Ok(t),
            Param::Device(_) => Err(Self::uploaded(what)),
        }
    }

    fn uploaded(what: &str) -> Error {
        Error::Graph(format!(
            "`{what}`: a chunked forward slices host weights, and these were uploaded at load \
             (read them with a host loader)"
        ))
    }
}

/// Where the tensors come from.
#[derive(Clone, Copy)]
pub(crate) enum Source<'a> {
    /// A weight file: keys it holds that no layer reads are reported as unexpected.
    File(&'a WeightFile),
    /// Host tensors by state_dict name: keys no layer reads are reported as unexpected.
    Map(&'a Tensors),
    /// A tensor source keyed by state_dict name (fixtures, tests); unused keys are not known.
    Fn(&'a dyn Fn(&str) -> Result<HostTensor>),
    /// Random weights of the expected shapes from this seed (benchmarks of configs that have no
    /// checkpoint).
    Random(u64),
}

#[derive(Default)]
struct Problems {
    missing: Vec<String>,
    mismatched: Vec<String>,
    /// Present with the right shape but not readable (say an unsupported dtype).
    unreadable: Vec<String>,
}

pub(crate) struct Loader<'a> {
    /// None for a loader that only reads and checks host tensors.
    gpu: Option<&'a Gpu>,
    pub dtype: DType,
    source: Source<'a>,
    problems: RefCell<Problems>,
    used: RefCell<BTreeSet<String>>,
    /// Stored keys under these prefixes that no layer reads are not reported as unexpected.
    ignored: Vec<String>,
}

/// Uniform weights with the variance of N(0, 1/fan_in) (rank-1 tensors: 1 + U(+-0.1) gains
/// would be nicer, but GroupNorm renormalises, so U(+-1) gains and biases only scale outputs).
fn random_tensor(seed: u64, key: &str, shape: &[usize]) -> HostTensor {
    let mut h = seed ^ 0xcbf2_9ce4_8422_2325;
    for b in key.bytes() {
        h = (h ^ b as u64).wrapping_mul(0x100_0000_01b3);
    }
    let fan_in: usize = shape.iter().skip(1).product::<usize>().max(1);
    let scale = (3.0 / fan_in as f32).sqrt();
    HostTensor::random(shape.to_vec(), h, scale)
}

impl<'a> Loader<'a> {
    pub fn new(gpu: &'a Gpu, dtype: DType, source: Source<'a>) -> Self {
        Loader {
            gpu: Some(gpu),
            dtype,
            source,
            problems: Default::default(),
            used: Default::default(),
            ignored: Vec::new(),
        }
    }

    /// A loader that reads and checks host tensors only: layers loaded through it keep their
    /// weights on the host ([`Param::Host`]) and upload them later, sliced to the activation
    /// chunking of each graph.
    pub fn host(source: Source<'a>) -> Self {
        Loader {
            gpu: None,
            dtype: DType::F32,
            source,
            problems: Default::default(),
            used: Default::default(),
            ignored: Vec::new(),
        }
    }

    /// Stored keys starting with `prefix` that no layer reads are not reported as unexpected
    /// (say `pooler.` in a HF BertModel file); a whole key works as its own prefix.
    pub fn ignore_prefix(mut self, prefix: impl Into<String>) -> Self {
        self.ignored.push(prefix.into());
        self
    }

    /// Tensor `key` as stored (f32), which must have `shape`; a zero stand-in (and a recorded
    /// problem) when it is missing, unreadable or misshapen.
    pub fn tensor(&self, key: &str, shape: &[usize]) -> Result<HostTensor> {
        self.used.borrow_mut().insert(key.to_string());
        let found = match self.source {
            Source::Random(seed) => return Ok(random_tensor(seed, key, shape)),
            Source::File(f) => match f.shape(key) {
                None => {
                    self.missing(key, shape);
                    None
                }
                Some(s) if s != shape => {
                    self.mismatch(key, shape, s);
                    None
                }
                Some(_) => match f.tensor(key) {
                    Ok(t) => Some(t),
                    Err(e) => {
                        self.problems
                            .borrow_mut()
                            .unreadable
                            .push(format!("  unreadable `{key}`: {e}"));
                        None
                    }
                },
            },
            // A tensor source says why it has no `key` in its error.
            Source::Map(m) => match m.get(key) {
                None => {
                    self.missing(key, shape);
                    None
                }
                Some(t) => Some(t.clone()),
            },
            Source::Fn(get) => match get(key) {
                Ok(t) => Some(t),
                Err(e) => {
                    self.problems
                        .borrow_mut()
                        .missing
                        .push(format!("  `{key}` (expected {shape:?}): {e}"));
                    None
                }
            },
        };
        match found {
            Some(t) if t.shape == shape => return Ok(t),
            Some(t) => self.mismatch(key, shape, &t.shape),
            None => {}
        }
        // A stand-in lets loading continue and find the remaining problems.
        Ok(HostTensor::zeros(shape.to_vec()))
    }

    /// Checks that `key` is there with `shape` (and, in a file, a dtype the loader converts)
    /// without reading it; false (and a recorded problem) if not.
    pub fn check(&self, key: &str, shape: &[usize]) -> Result<bool> {
        let found = match self.source {
            Source::File(f) => f.shape(key).map(<[usize]>::to_vec),
            Source::Map(m) => m.get(key).map(|t| t.shape.clone()),
            Source::Fn(_) | Source::Random(_) => return Ok(self.tensor(key, shape)?.shape == shape),
        };
        self.used.borrow_mut().insert(key.to_string());
        match found {
            None => self.missing(key, shape),
            Some(s) if s != shape => self.mismatch(key, shape, &s),
            Some(_) => match self.source {
                // A dtype no read could convert (F64, F8, ...).
                Source::File(f) => match f.stored_dtype(key) {
                    Some(d) if !convertible(d) => self.problems.borrow_mut().unreadable.push(
                        format!("  unsupported dtype {}: {d:?}", f.describe_key(key)),
                    ),
                    _ => return Ok(true),
                },
                _ => return Ok(true),
            },
        }
        Ok(false)
    }

    fn missing(&self, key: &str, shape: &[usize]) {
        self.problems
            .borrow_mut()
            .missing
            .push(format!("  missing `{key}`: expected {shape:?}"));
    }

    fn mismatch(&self, key: &str, want: &[usize], found: &[usize]) {
        let key = self.describe(key);
        self.problems.borrow_mut().mismatched.push(format!(
            "  shape mismatch {key}: expected {want:?}, found {found:?}"
        ));
    }

    /// `key` as errors show it (with its stored name, when a file's remap renamed it).
    fn describe(&self, key: &str) -> String {
        match self.source {
            Source::File(f) => f.describe_key(key),
            _ => format!("`{key}`"),
        }
    }

    /// Uploads a host tensor derived from `key` (perhaps re-tiled) in the storage dtype, naming
    /// the file and the key if the device cannot hold it.
    pub fn upload(&self, key: &str, host: &HostTensor) -> Result<Tensor> {
        let gpu = self.gpu.ok_or_else(|| {
            Error::Invalid(format!("`{key}`: a host-only weight loader cannot upload"))
        })?;
        match self.source {
            Source::File(f) => f.upload_host(gpu, key, host, self.dtype),
            _ => Tensor::upload(gpu, host, self.dtype),
        }
    }

    /// `host`, read under `key`, as a layer keeps it ([`Param`]): a device loader uploads it,
    /// re-laid out by `layout` when given (the layout the layer's kernels read); a host loader
    /// keeps it as read.
    pub fn keep(
        &self,
        key: &str,
        host: HostTensor,
        layout: Option<fn(&HostTensor) -> Result<HostTensor>>,
    ) -> Result<Param> {
        if self.gpu.is_none() {
            return Ok(Param::Host(host));
        }
        let t = match layout {
            Some(f) => self.upload(key, &f(&host)?)?,
            None => self.upload(key, &host)?,
        };
        Ok(Param::Device(t))
    }

    /// `tensor(key, shape)` uploaded as it is.
    pub fn param(&self, key: &str, shape: &[usize]) -> Result<Tensor> {
        let host = self.tensor(key, shape)?;
        self.upload(key, &host)
    }

    /// Ends loading: one error listing every missing, misshapen and unused key of `what`.
    pub fn finish(self, what: &str) -> Result<()> {
        let Problems {
            missing,
            mismatched,
            unreadable,
        } = self.problems.into_inner();
        let used = self.used.into_inner();
        let ignored = &self.ignored;
        let unused = |k: &str| !used.contains(k) && !ignored.iter().any(|p| k.starts_with(p));
        let unexpected: Vec<String> = match self.source {
            Source::File(f) => f
                .keys()
                .filter(|k| unused(k))
                .map(|k| {
                    let shape = f.shape(k).unwrap_or(&[]);
                    let key = f.describe_key(k);
                    match f.stored_dtype(k) {
                        Some(d) => format!("  unexpected {key}: found {shape:?} {d:?}"),
                        None => format!("  unexpected {key}: found {shape:?}"),
                    }
                })
                .collect(),
            Source::Map(m) => m
                .iter()
                .filter(|(k, _)| unused(k))
                .map(|(k, t)| format!("  unexpected `{k}`: found {:?}", t.shape))
                .collect(),
            Source::Fn(_) | Source::Random(_) => Vec::new(),
        };
        let total = missing.len() + unexpected.len() + mismatched.len() + unreadable.len();
        if total == 0 {
            return Ok(());
        }
        let mut msg = format!(
            "{what} weights do not match the config ({total} problems): {} missing, {} \
             unexpected, {} shape mismatches, {} unreadable",
            missing.len(),
            unexpected.len(),
            mismatched.len(),
            unreadable.len()
        );
        let lines = missing.iter().chain(&unexpected).chain(&mismatched);
        for line in lines.chain(&unreadable) {
            msg.push('\n');
            msg.push_str(line);
        }
        Err(match self.source {
            Source::File(f) => Error::file(f.path(), msg),
            _ => Error::Invalid(msg),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ignored_prefixes_are_not_unexpected_but_missing_keys_still_are() {
        let mut m = Tensors::new();
        for k in ["a.weight", "pooler.dense.weight", "embeddings.position_ids"] {
            m.insert(k.to_string(), HostTensor::zeros([2]));
        }
        let l = Loader::host(Source::Map(&m))
            .ignore_prefix("pooler.")
            .ignore_prefix("embeddings.position_ids");
        l.tensor("a.weight", &[2]).unwrap();
        l.finish("test").expect("ignored keys are not reported");

        let l = Loader::host(Source::Map(&m)).ignore_prefix("pooler.");
        l.tensor("a.weight", &[2]).unwrap();
        l.tensor("b.weight", &[3]).unwrap();
        let e = l.finish("test").unwrap_err().to_string();
        assert!(
            e.contains("1 missing, 1 unexpected")
                && e.contains("unexpected `embeddings.position_ids`")
                && !e.contains("pooler."),
            "{e}"
        );
    }
}
