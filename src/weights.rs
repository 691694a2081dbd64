//! The safetensors file format: one file per component, PyTorch state_dict keys and layouts.
//!
//! [`WeightFile::open`] reads the whole file once and validates the safetensors header; tensors
//! are converted to f32 host tensors on request ([`WeightFile::tensor`]) and uploaded in the
//! storage dtype a model picks ([`WeightFile::upload`]). Models re-tile (transpose, pack) host
//! tensors before upload where their kernels want another layout; the file stays PyTorch-native.
//!
//! Accepted dtypes: F32, F16 and BF16 (converted to f32), and integer or bool tensors whose values
//! are exact in f32 (|v| <= 2^24: token ids, masks, timesteps). Anything else (F64, F8, ...) is an
//! error naming the file, the key and the dtype.
//!
//! `__metadata__` (written by `python/ardup_ref/export.py`): `ardup_format` ("1"), `component`,
//! `arch`, `config` (JSON object, authoritative), `dtype`, `layout`. All are optional so that a
//! third-party file (say diffusers' sd-vae-ft-mse, whose metadata is only `format: pt`) still
//! opens; a model that needs them asks through [`WeightFile::config`] and gets a named error.
//!
//! Alternative naming schemes are folded onto the canonical names by a [`KeyMap`]
//! ([`WeightFile::remap`]). Checking keys against what a model expects is not this module's:
//! `nn::Loader` does it as models load, and `models::weights::WeightSpec::check`, a thin wrapper
//! over it, for a declared key list; both report every missing key, unexpected key, shape
//! mismatch and unsupported dtype in one error.
//!
//! Precomputed text embeddings (the route for encoders we do not run, e.g. T5-XXL) live in a
//! safetensors file under the names [`TEXT_HIDDEN`] `[B, L, D]` (token states), [`TEXT_MASK`]
//! `[B, L]` (1 = real token, 0 = padding) and [`TEXT_POOLED`] `[B, D']` (sentence vector); any of
//! them may be absent except that a mask needs token states, and at least one of hidden/pooled
//! must be present. See [`TextEmbeddings`]. [`write_safetensors`] and [`safetensors_bytes`] write
//! files whose headers are the same bytes in every process.

use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};

use safetensors::tensor::{Dtype, SafeTensors, TensorView};
use serde_json::Value;

use crate::error::{Error, Result};
use crate::gpu::Gpu;
use crate::tensor::{DType, HostTensor, Tensor};

/// The `ardup_format` this loader reads.
pub const FORMAT_VERSION: &str = "1";

/// Tensor names of a precomputed text-embedding file.
pub const TEXT_HIDDEN: &str = "text.hidden";
pub const TEXT_MASK: &str = "text.mask";
pub const TEXT_POOLED: &str = "text.pooled";

/// Integers above this lose exactness as f32.
const F32_EXACT_INT: f64 = (1u64 << 24) as f64;

/// The file's `__metadata__`, with the ardup fields pulled out and `config` parsed.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct WeightMeta {
    pub format: Option<String>,
    pub component: Option<String>,
    pub arch: Option<String>,
    pub config: Option<Value>,
    pub dtype: Option<String>,
    pub layout: Option<String>,
    /// Every metadata entry, the ardup ones included (e.g. `max_seq_length`, `sentences`).
    pub raw: BTreeMap<String, String>,
}

/// What a [`KeyMap`] does with one key.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Mapped {
    /// The key already has its canonical name.
    Keep,
    /// Canonical name. `squeeze_1x1` drops trailing `[1, 1]` kernel dims of a rank-4 tensor, for
    /// checkpoints that store a linear layer as a 1x1 conv (CompVis attention q/k/v/proj_out);
    /// the data is unchanged, only the shape.
    Rename { key: String, squeeze_1x1: bool },
    /// Not part of the model (training-only state such as a GAN discriminator's `loss.*`).
    Drop,
}

/// Maps a stored key name onto the name a model reads it by.
pub type KeyMap = dyn Fn(&str) -> Mapped;

/// Host weights by (canonical) key, f32.
pub type Tensors = BTreeMap<String, HostTensor>;

#[derive(Debug, Clone)]
struct Entry {
    /// Name in the file (differs from the map key after a remap).
    stored: String,
    dtype: Dtype,
    shape: Vec<usize>,
    /// Absolute byte range in the file.
    start: usize,
    end: usize,
}

/// One safetensors file, read into memory once.
pub struct WeightFile {
    path: PathBuf,
    bytes: Vec<u8>,
    meta: WeightMeta,
    entries: BTreeMap<String, Entry>,
}

impl std::fmt::Debug for WeightFile {
    // The raw bytes run to hundreds of MB; a panic message must not print them.
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "WeightFile({}, {} tensors, arch {:?})",
            self.path.display(),
            self.entries.len(),
            self.meta.arch
        )
    }
}

impl WeightFile {
    pub fn open(path: impl AsRef<Path>) -> Result<Self> {
        let path = path.as_ref();
        let bytes =
            std::fs::read(path).map_err(|e| Error::file(path, format!("cannot read: {e}")))?;
        Self::from_bytes(path, bytes)
    }

    /// Parses `bytes` as if read from `path` (the name used in errors).
    pub fn from_bytes(path: impl Into<PathBuf>, bytes: Vec<u8>) -> Result<Self> {
        let path = path.into();
        let (header_len, header) = SafeTensors::read_metadata(&bytes)
            .map_err(|e| Error::file(&path, format!("not a valid safetensors file: {e}")))?;
        let data_start = 8 + header_len;
        let entries = header
            .tensors()
            .into_iter()
            .map(|(name, info)| {
                let entry = Entry {
                    stored: name.clone(),
                    dtype: info.dtype,
                    shape: info.shape.clone(),
                    start: data_start + info.data_offsets.0,
                    end: data_start + info.data_offsets.1,
                };
                (name, entry)
            })
            .collect();
        let meta = parse_meta(&path, header.metadata().as_ref())?;
        Ok(WeightFile {
            path,
            bytes,
            meta,
            entries,
        })
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    pub fn meta(&self) -> &WeightMeta {
        &self.meta
    }

    /// Tensor names (after any remap), sorted.
    pub fn keys(&self) -> impl Iterator<Item = &str> {
        self.entries.keys().map(String::as_str)
    }

    pub fn len(&self) -> usize {
        self.entries.len()
    }

    pub fn is_empty(&self) -> bool {
        self.entries.is_empty()
    }

    pub fn contains(&self, key: &str) -> bool {
        self.entries.contains_key(key)
    }

    pub fn shape(&self, key: &str) -> Option<&[usize]> {
        self.entries.get(key).map(|e| e.shape.as_slice())
    }

    /// Stored safetensors dtype of `key`.
    pub fn stored_dtype(&self, key: &str) -> Option<Dtype> {
        self.entries.get(key).map(|e| e.dtype)
    }

    /// Errors unless the file's `arch` is one of `archs`.
    pub fn require_arch(&self, archs: &[&str]) -> Result<&str> {
        match self.meta.arch.as_deref() {
            Some(a) if archs.contains(&a) => Ok(a),
            found => {
                let want: Vec<String> = archs.iter().map(|a| format!("`{a}`")).collect();
                let held = match found {
                    Some(a) => format!("holds `{a}` weights"),
                    None => "names no `arch` in its metadata".to_string(),
                };
                Err(self.err(format!(
                    "{held}, where {} weights are expected (is this the right component?)",
                    want.join(" or ")
                )))
            }
        }
    }

    /// Typed access to the metadata `config` object.
    pub fn config(&self) -> Result<Config<'_>> {
        match &self.meta.config {
            Some(value) => Ok(Config {
                path: &self.path,
                value,
            }),
            None => {
                Err(self.err("metadata has no `config` (was it written by the ardup exporter?)"))
            }
        }
    }

    /// Renames keys through `map`; maps compose when applied in turn. Two keys landing on one
    /// name is an error listing every collision.
    pub fn remap(mut self, map: &KeyMap) -> Result<Self> {
        let mut out: BTreeMap<String, Entry> = BTreeMap::new();
        let mut collisions = Vec::new();
        for (key, mut entry) in std::mem::take(&mut self.entries) {
            let name = match map(&key) {
                Mapped::Keep => key,
                Mapped::Drop => continue,
                Mapped::Rename {
                    key: name,
                    squeeze_1x1,
                } => {
                    if squeeze_1x1 && entry.shape.len() == 4 && entry.shape[2..] == [1, 1] {
                        entry.shape.truncate(2);
                    }
                    name
                }
            };
            if let Some(prev) = out.get(&name) {
                collisions.push(format!(
                    "  `{}` and `{}` both map to `{name}`",
                    prev.stored, entry.stored
                ));
                continue;
            }
            out.insert(name, entry);
        }
        if !collisions.is_empty() {
            return Err(self.err(format!("key remap collisions:\n{}", collisions.join("\n"))));
        }
        self.entries = out;
        Ok(self)
    }

    /// `key` as an f32 host tensor. Weights and latents are floats: a tensor stored as an
    /// integer type is refused rather than converted (see [`WeightFile::tensor_any`]).
    pub fn tensor(&self, key: &str) -> Result<HostTensor> {
        let entry = self.entry(key)?;
        if !matches!(entry.dtype, Dtype::F32 | Dtype::F16 | Dtype::BF16) {
            return Err(self.err(format!(
                "tensor {} is stored as {:?} where floats (F32, F16, BF16) are expected",
                self.describe(key, entry),
                entry.dtype
            )));
        }
        self.tensor_any(key)
    }

    /// `key` as f32 whatever its stored type (integers converted exactly): for masks and ids.
    pub fn tensor_any(&self, key: &str) -> Result<HostTensor> {
        let entry = self.entry(key)?;
        let raw = &self.bytes[entry.start..entry.end];
        let data = to_f32(raw, entry.dtype)
            .map_err(|why| self.err(format!("tensor {}: {why}", self.describe(key, entry))))?;
        let t = HostTensor::new(entry.shape.clone(), data)?;
        t.ensure_finite(|| {
            format!(
                "{}: tensor {}",
                self.path.display(),
                self.describe(key, entry)
            )
        })?;
        Ok(t)
    }

    /// Uploads `key` in storage dtype `dtype`.
    pub fn upload(&self, gpu: &Gpu, key: &str, dtype: DType) -> Result<Tensor> {
        let host = self.tensor(key)?;
        self.upload_host(gpu, key, &host, dtype)
    }

    /// Uploads a host tensor derived from `key` (for instance re-tiled), naming the file and the
    /// key if the device cannot hold it.
    pub fn upload_host(
        &self,
        gpu: &Gpu,
        key: &str,
        host: &HostTensor,
        dtype: DType,
    ) -> Result<Tensor> {
        let what = format!("{}: `{key}`", self.path.display());
        if dtype == DType::F16 && !gpu.supports_f16() {
            return Err(Error::Invalid(format!(
                "{what}: f16 storage requested but the adapter lacks SHADER_F16"
            )));
        }
        gpu.check_buffer_size(&what, host.desc(dtype).buffer_bytes())?;
        Tensor::upload(gpu, host, dtype)
    }

    /// Reads the precomputed text embeddings stored under [`TEXT_HIDDEN`], [`TEXT_MASK`] and
    /// [`TEXT_POOLED`]; other tensors in the file are ignored.
    pub fn text_embeddings(&self) -> Result<TextEmbeddings> {
        let get = |k: &str| self.contains(k).then(|| self.tensor(k)).transpose();
        let emb = TextEmbeddings {
            hidden: get(TEXT_HIDDEN)?,
            mask: self
                .contains(TEXT_MASK)
                .then(|| self.tensor_any(TEXT_MASK))
                .transpose()?,
            pooled: get(TEXT_POOLED)?,
        };
        emb.validate().map_err(|m| self.err(m))?;
        Ok(emb)
    }

    fn entry(&self, key: &str) -> Result<&Entry> {
        self.entries.get(key).ok_or_else(|| {
            self.err(format!(
                "no tensor `{key}` (the file has {} tensors)",
                self.entries.len()
            ))
        })
    }

    /// `key` in backquotes, with the name it is stored under when a remap renamed it.
    pub(crate) fn describe_key(&self, key: &str) -> String {
        match self.entries.get(key) {
            Some(e) => self.describe(key, e),
            None => format!("`{key}`"),
        }
    }

    fn describe(&self, key: &str, entry: &Entry) -> String {
        if entry.stored == key {
            format!("`{key}`")
        } else {
            format!("`{key}` (stored as `{}`)", entry.stored)
        }
    }

    fn err(&self, message: impl Into<String>) -> Error {
        Error::file(&self.path, message)
    }
}

fn parse_meta(path: &Path, raw: Option<&HashMap<String, String>>) -> Result<WeightMeta> {
    let raw: BTreeMap<String, String> = raw
        .map(|m| m.iter().map(|(k, v)| (k.clone(), v.clone())).collect())
        .unwrap_or_default();
    let config = match raw.get("config") {
        None => None,
        Some(text) => {
            let value: Value = serde_json::from_str(text)
                .map_err(|e| Error::file(path, format!("metadata `config` is not JSON: {e}")))?;
            if !value.is_object() {
                return Err(Error::file(path, "metadata `config` is not a JSON object"));
            }
            Some(value)
        }
    };
    let format = raw.get("ardup_format").cloned();
    if let Some(f) = &format {
        if f != FORMAT_VERSION {
            return Err(Error::file(
                path,
                format!(
                    "ardup_format {f:?} is not supported (this build reads {FORMAT_VERSION:?})"
                ),
            ));
        }
    }
    Ok(WeightMeta {
        format,
        component: raw.get("component").cloned(),
        arch: raw.get("arch").cloned(),
        config,
        dtype: raw.get("dtype").cloned(),
        layout: raw.get("layout").cloned(),
        raw,
    })
}

pub(crate) fn convertible(dtype: Dtype) -> bool {
    use Dtype::*;
    matches!(
        dtype,
        F32 | F16 | BF16 | BOOL | U8 | I8 | U16 | I16 | U32 | I32 | U64 | I64
    )
}

/// Little-endian stored values to f32; integers must be exact in f32.
fn to_f32(raw: &[u8], dtype: Dtype) -> std::result::Result<Vec<f32>, String> {
    fn le<const N: usize>(raw: &[u8]) -> impl Iterator<Item = [u8; N]> + '_ {
        raw.chunks_exact(N)
            .map(|c| c.try_into().expect("chunk of N"))
    }
    let floats: Vec<f32> = match dtype {
        Dtype::F32 => le::<4>(raw).map(f32::from_le_bytes).collect(),
        Dtype::F16 => le::<2>(raw)
            .map(|b| half::f16::from_bits(u16::from_le_bytes(b)).to_f32())
            .collect(),
        Dtype::BF16 => le::<2>(raw)
            .map(|b| half::bf16::from_bits(u16::from_le_bytes(b)).to_f32())
            .collect(),
        Dtype::BOOL | Dtype::U8 => exact(raw.iter().map(|&v| v as f64))?,
        Dtype::I8 => exact(raw.iter().map(|&v| v as i8 as f64))?,
        Dtype::U16 => exact(le::<2>(raw).map(|b| u16::from_le_bytes(b) as f64))?,
        Dtype::I16 => exact(le::<2>(raw).map(|b| i16::from_le_bytes(b) as f64))?,
        Dtype::U32 => exact(le::<4>(raw).map(|b| u32::from_le_bytes(b) as f64))?,
        Dtype::I32 => exact(le::<4>(raw).map(|b| i32::from_le_bytes(b) as f64))?,
        Dtype::U64 => exact(le::<8>(raw).map(|b| u64::from_le_bytes(b) as f64))?,
        Dtype::I64 => exact(le::<8>(raw).map(|b| i64::from_le_bytes(b) as f64))?,
        other => {
            return Err(format!(
                "dtype {other:?} is not supported (F32, F16, BF16, or integers exact in f32)"
            ))
        }
    };
    Ok(floats)
}

fn exact(values: impl Iterator<Item = f64>) -> std::result::Result<Vec<f32>, String> {
    values
        .enumerate()
        .map(|(i, v)| {
            if v.abs() <= F32_EXACT_INT {
                Ok(v as f32)
            } else {
                Err(format!(
                    "integer {v} at flat index {i} is not exact in f32 (|v| > 2^24)"
                ))
            }
        })
        .collect()
}

/// Typed view of a file's `config` JSON; errors name the file and the key.
#[derive(Debug, Clone, Copy)]
pub struct Config<'a> {
    path: &'a Path,
    value: &'a Value,
}

impl<'a> Config<'a> {
    pub fn value(&self) -> &'a Value {
        self.value
    }

    pub fn get(&self, key: &str) -> Option<&'a Value> {
        self.value.get(key).filter(|v| !v.is_null())
    }

    pub fn usize(&self, key: &str) -> Result<usize> {
        let v = self.require(key)?;
        v.as_u64()
            .map(|n| n as usize)
            .ok_or_else(|| self.wrong(key, "a non-negative integer", v))
    }

    pub fn f32(&self, key: &str) -> Result<f32> {
        let v = self.require(key)?;
        v.as_f64()
            .map(|x| x as f32)
            .ok_or_else(|| self.wrong(key, "a number", v))
    }

    pub fn bool(&self, key: &str) -> Result<bool> {
        let v = self.require(key)?;
        v.as_bool().ok_or_else(|| self.wrong(key, "a boolean", v))
    }

    pub fn str(&self, key: &str) -> Result<&'a str> {
        let v = self.require(key)?;
        v.as_str().ok_or_else(|| self.wrong(key, "a string", v))
    }

    pub fn usize_list(&self, key: &str) -> Result<Vec<usize>> {
        let v = self.require(key)?;
        let items = v
            .as_array()
            .ok_or_else(|| self.wrong(key, "a list of integers", v))?;
        items
            .iter()
            .map(|x| x.as_u64().map(|n| n as usize))
            .collect::<Option<Vec<_>>>()
            .ok_or_else(|| self.wrong(key, "a list of integers", v))
    }

    pub fn f32_list(&self, key: &str) -> Result<Vec<f32>> {
        let v = self.require(key)?;
        let items = v
            .as_array()
            .ok_or_else(|| self.wrong(key, "a list of numbers", v))?;
        items
            .iter()
            .map(|x| x.as_f64().map(|n| n as f32))
            .collect::<Option<Vec<_>>>()
            .ok_or_else(|| self.wrong(key, "a list of numbers", v))
    }

    /// `key` if present, else `default` (present with the wrong type is still an error).
    pub fn usize_or(&self, key: &str, default: usize) -> Result<usize> {
        match self.get(key) {
            None => Ok(default),
            Some(_) => self.usize(key),
        }
    }

    pub fn f32_or(&self, key: &str, default: f32) -> Result<f32> {
        match self.get(key) {
            None => Ok(default),
            Some(_) => self.f32(key),
        }
    }

    pub fn bool_or(&self, key: &str, default: bool) -> Result<bool> {
        match self.get(key) {
            None => Ok(default),
            Some(_) => self.bool(key),
        }
    }

    fn require(&self, key: &str) -> Result<&'a Value> {
        self.get(key)
            .ok_or_else(|| Error::file(self.path, format!("config has no `{key}`")))
    }

    fn wrong(&self, key: &str, want: &str, found: &Value) -> Error {
        Error::file(
            self.path,
            format!("config `{key}` should be {want}, found {found}"),
        )
    }
}

/// Precomputed text-encoder outputs (see the module docs for the tensor names).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct TextEmbeddings {
    /// Token states `[B, L, D]`.
    pub hidden: Option<HostTensor>,
    /// `[B, L]`, 1 for real tokens and 0 for padding. Absent means every token is real.
    pub mask: Option<HostTensor>,
    /// Sentence vectors `[B, D']`.
    pub pooled: Option<HostTensor>,
}

impl TextEmbeddings {
    pub fn read(path: impl AsRef<Path>) -> Result<Self> {
        WeightFile::open(path)?.text_embeddings()
    }

    /// Batch size.
    pub fn batch(&self) -> usize {
        let from = |t: &Option<HostTensor>| t.as_ref().map(|t| t.shape[0]);
        from(&self.hidden).or(from(&self.pooled)).unwrap_or(0)
    }

    /// The mask, or all ones `[B, L]` when the file has none; None without token states.
    pub fn mask_or_ones(&self) -> Option<HostTensor> {
        if let Some(m) = &self.mask {
            return Some(m.clone());
        }
        let h = self.hidden.as_ref()?;
        Some(HostTensor::from_fn([h.shape[0], h.shape[1]], |_| 1.0))
    }

    /// Checks ranks, agreeing batch and length, and a 0/1 mask.
    pub fn validate(&self) -> std::result::Result<(), String> {
        if self.mask.is_some() && self.hidden.is_none() {
            return Err(format!("`{TEXT_MASK}` given without `{TEXT_HIDDEN}`"));
        }
        if self.hidden.is_none() && self.pooled.is_none() {
            return Err(format!(
                "text embeddings need `{TEXT_HIDDEN}` [B, L, D] or `{TEXT_POOLED}` [B, D]; found neither"
            ));
        }
        if let Some(h) = &self.hidden {
            if h.shape.len() != 3 {
                return Err(format!(
                    "`{TEXT_HIDDEN}` must be [B, L, D], found {:?}",
                    h.shape
                ));
            }
        }
        if let Some(p) = &self.pooled {
            let b = self.hidden.as_ref().map(|h| h.shape[0]);
            if p.shape.len() != 2 || b.is_some_and(|b| b != p.shape[0]) {
                return Err(format!(
                    "`{TEXT_POOLED}` must be [B, D] with B = {}, found {:?}",
                    b.map_or("any".into(), |b| b.to_string()),
                    p.shape
                ));
            }
        }
        if let (Some(m), Some(h)) = (&self.mask, &self.hidden) {
            if m.shape != h.shape[..2] {
                return Err(format!(
                    "`{TEXT_MASK}` must be [B, L] = {:?}, found {:?}",
                    &h.shape[..2],
                    m.shape
                ));
            }
            if let Some(v) = m.data.iter().find(|&&v| v != 0.0 && v != 1.0) {
                return Err(format!("`{TEXT_MASK}` must hold 0 or 1, found {v}"));
            }
        }
        Ok(())
    }

    /// Writes the present tensors as f32, with `extra` added to the metadata.
    pub fn write(&self, path: impl AsRef<Path>, extra: &BTreeMap<String, String>) -> Result<()> {
        let path = path.as_ref();
        self.validate().map_err(|m| Error::file(path, m))?;
        let named = [
            (TEXT_HIDDEN, &self.hidden),
            (TEXT_MASK, &self.mask),
            (TEXT_POOLED, &self.pooled),
        ];
        let present: Vec<(&str, &HostTensor, Vec<u8>)> = named
            .iter()
            .filter_map(|(k, t)| t.as_ref().map(|t| (*k, t, f32_le_bytes(&t.data))))
            .collect();
        let views = present
            .iter()
            .map(|(k, t, bytes)| {
                TensorView::new(Dtype::F32, t.shape.clone(), bytes)
                    .map(|v| (k.to_string(), v))
                    .map_err(|e| Error::file(path, format!("tensor `{k}`: {e}")))
            })
            .collect::<Result<Vec<_>>>()?;
        let mut meta: std::collections::BTreeMap<String, String> =
            extra.clone().into_iter().collect();
        meta.insert("ardup_format".into(), FORMAT_VERSION.into());
        meta.insert("component".into(), "text_embeddings".into());
        meta.insert("dtype".into(), "f32".into());
        meta.insert("layout".into(), "BLD".into());
        let bytes = safetensors_bytes(views, &meta).map_err(|e| Error::file(path, e))?;
        std::fs::write(path, bytes).map_err(|e| Error::file(path, format!("cannot write: {e}")))
    }
}

fn f32_le_bytes(data: &[f32]) -> Vec<u8> {
    data.iter().flat_map(|v| v.to_le_bytes()).collect()
}

/// Writes f32 tensors with string metadata.
pub fn write_safetensors(
    path: &std::path::Path,
    tensors: &[(&str, &HostTensor)],
    meta: &BTreeMap<String, String>,
) -> Result<()> {
    let bytes: Vec<Vec<u8>> = tensors
        .iter()
        .map(|(_, t)| t.data.iter().flat_map(|v| v.to_le_bytes()).collect())
        .collect();
    let views = tensors
        .iter()
        .zip(&bytes)
        .map(|((name, t), b)| {
            safetensors::tensor::TensorView::new(
                safetensors::tensor::Dtype::F32,
                t.shape.clone(),
                b,
            )
            .map(|v| (name.to_string(), v))
            .map_err(|e| Error::file(path, format!("tensor `{name}`: {e}")))
        })
        .collect::<Result<Vec<_>>>()?;
    let bytes = safetensors_bytes(views, meta).map_err(|e| Error::file(path, e))?;
    std::fs::write(path, bytes).map_err(|e| Error::file(path, format!("cannot write: {e}")))
}

/// A safetensors file whose header lists every key sorted, so that the same tensors and
/// metadata are the same bytes in every process: the crate writes the metadata map in
/// `HashMap` order, which differs from run to run.
pub fn safetensors_bytes<'a>(
    views: Vec<(String, safetensors::tensor::TensorView<'a>)>,
    meta: &BTreeMap<String, String>,
) -> std::result::Result<Vec<u8>, String> {
    let meta: HashMap<String, String> = meta.clone().into_iter().collect();
    let bytes =
        safetensors::serialize(views, Some(meta)).map_err(|e| format!("cannot serialize: {e}"))?;
    let header_len = u64::from_le_bytes(bytes[..8].try_into().expect("8 bytes")) as usize;
    // serde_json's map is a BTreeMap here (no preserve_order), so a round trip sorts the keys.
    let header: serde_json::Value = serde_json::from_slice(&bytes[8..8 + header_len])
        .map_err(|e| format!("header the crate wrote does not parse: {e}"))?;
    let mut text = header.to_string();
    // The data section stays 8-byte aligned, padded with spaces as the crate does.
    text.push_str(&" ".repeat((8 - text.len() % 8) % 8));
    let mut out = Vec::with_capacity(8 + text.len() + bytes.len() - 8 - header_len);
    out.extend_from_slice(&(text.len() as u64).to_le_bytes());
    out.extend_from_slice(text.as_bytes());
    out.extend_from_slice(&bytes[8 + header_len..]);
    Ok(out)
}

#[cfg(test)]
mod safetensors_tests {
    use super::*;

    #[test]
    fn metadata_keys_are_written_sorted_and_read_back() {
        let data = [1.0f32, 2.0, 3.0]
            .iter()
            .flat_map(|v| v.to_le_bytes())
            .collect::<Vec<u8>>();
        let view = || {
            safetensors::tensor::TensorView::new(safetensors::tensor::Dtype::F32, vec![3], &data)
                .unwrap()
        };
        let meta: BTreeMap<String, String> = (0..40)
            .map(|i| (format!("key{i:02}"), format!("{i}")))
            .collect();
        let a = safetensors_bytes(vec![("w".into(), view())], &meta).unwrap();
        let b = safetensors_bytes(vec![("w".into(), view())], &meta).unwrap();
        assert_eq!(a, b);
        let n = u64::from_le_bytes(a[..8].try_into().unwrap()) as usize;
        assert_eq!((8 + n) % 8, 0, "data section aligned");
        let header = std::str::from_utf8(&a[8..8 + n]).unwrap();
        let positions: Vec<usize> = meta
            .keys()
            .map(|k| header.find(&format!("\"{k}\"")).unwrap())
            .collect();
        assert!(
            positions.windows(2).all(|w| w[0] < w[1]),
            "keys out of order: {header}"
        );
        let st = safetensors::SafeTensors::deserialize(&a).unwrap();
        assert_eq!(st.tensor("w").unwrap().data(), &data[..]);
        let (_, parsed) = safetensors::SafeTensors::read_metadata(&a).unwrap();
        assert_eq!(parsed.metadata().as_ref().unwrap().len(), 40);
    }
}
