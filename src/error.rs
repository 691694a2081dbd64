//! Library error type. Every variant names what went wrong and where (file, tensor, op, limit).

use std::path::PathBuf;

pub type Result<T, E = Error> = std::result::Result<T, E>;

#[derive(Debug, thiserror::Error)]
pub enum Error {
    #[error("no adapter matches {wanted:?}; adapters found: {found}")]
    UnknownAdapter { wanted: String, found: String },

    #[error("no GPU adapter found ({0}); on Linux without a GPU install lavapipe: apt-get install mesa-vulkan-drivers libvulkan1")]
    NoAdapter(String),

    #[error("device request failed on {adapter}: {message}")]
    Device { adapter: String, message: String },

    #[error("shader {file}.wgsl entry point `{entry}` failed to compile: {message}")]
    Shader {
        file: String,
        entry: String,
        message: String,
    },

    #[error("unknown shader file {0}.wgsl (not registered in gpu::shaders)")]
    UnknownShader(String),

    #[error("{op}: {message}")]
    Shape { op: String, message: String },

    #[error("cannot run: tensor `{tensor}` needs {bytes} bytes ({:.1} MiB) in one binding, over this adapter's {limit_name} of {limit} bytes ({:.1} MiB); use a smaller batch, sample count or image size, or an adapter with larger limits", *bytes as f64 / 1048576.0, *limit as f64 / 1048576.0)]
    BindingLimit {
        tensor: String,
        bytes: u64,
        limit_name: &'static str,
        limit: u64,
    },

    #[error("{op}: dispatch of {workgroups:?} workgroups exceeds max_compute_workgroups_per_dimension = {limit}")]
    DispatchLimit {
        op: String,
        workgroups: [u32; 3],
        limit: u32,
    },

    #[error("graph: {0}")]
    Graph(String),

    #[error("op `{node}` ({op}) produced {what} in output {output}")]
    NonFinite {
        node: String,
        op: String,
        output: usize,
        what: String,
    },

    #[error("{what}: {count} of {total} values are not finite (first at flat index {first}: {value}); refusing to give an answer computed from it")]
    NotFinite {
        what: String,
        count: usize,
        total: usize,
        first: usize,
        value: f32,
    },

    #[error("GPU readback failed: {0}")]
    Readback(String),

    #[error("{path}: {message}")]
    File { path: PathBuf, message: String },

    #[error("{0}")]
    Invalid(String),

    #[error(transparent)]
    Io(#[from] std::io::Error),
}

impl Error {
    pub fn shape(op: impl Into<String>, message: impl Into<String>) -> Self {
        Error::Shape {
            op: op.into(),
            message: message.into(),
        }
    }

    pub fn file(path: impl Into<PathBuf>, message: impl Into<String>) -> Self {
        Error::File {
            path: path.into(),
            message: message.into(),
        }
    }
}
