//! The WGSL sources, one file per op family under `shaders/`, compiled into the binary.
//!
//! Storage dtype is the one thing a kernel cannot take from a uniform or an override constant, so
//! each source is instantiated per dtype: `elem`, `elem2` and `elem4` are aliases for the storage
//! scalar and vectors (f32 or f16), and arithmetic is done in f32 by converting at load and store.
//! Aliases are appended at the end and `enable f16;` is put on the first line without a newline,
//! so line numbers in compiler messages match the file.

use crate::error::{Error, Result};
use crate::tensor::DType;

/// (file stem, source). Register a new `shaders/<name>.wgsl` here.
pub const SHADERS: &[(&str, &str)] = &[(
    "elementwise",
    include_str!("../../shaders/elementwise.wgsl"),
)];

pub fn source(name: &str) -> Result<&'static str> {
    SHADERS
        .iter()
        .find(|(n, _)| *n == name)
        .map(|(_, s)| *s)
        .ok_or_else(|| Error::UnknownShader(name.to_string()))
}

/// The source as compiled for storage dtype `dtype`.
pub fn instantiate(name: &str, dtype: DType) -> Result<String> {
    let src = source(name)?;
    Ok(match dtype {
        DType::F32 => format!(
            "{src}\nalias elem = f32;\nalias elem2 = vec2<f32>;\nalias elem4 = vec4<f32>;\n"
        ),
        DType::F16 => format!(
            "enable f16; {src}\nalias elem = f16;\nalias elem2 = vec2<f16>;\nalias elem4 = vec4<f16>;\n"
        ),
        DType::U32 => format!(
            "{src}\nalias elem = u32;\nalias elem2 = vec2<u32>;\nalias elem4 = vec4<u32>;\n"
        ),
    })
}

/// Parses and validates with naga, naming the file in the error. `entry` is only for the message.
pub fn validate(name: &str, dtype: DType, entry: &str) -> Result<naga::Module> {
    let text = instantiate(name, dtype)?;
    let fail = |message: String| Error::Shader {
        file: name.to_string(),
        entry: entry.to_string(),
        message,
    };
    let module = naga::front::wgsl::parse_str(&text).map_err(|e| fail(e.emit_to_string(&text)))?;
    naga::valid::Validator::new(
        naga::valid::ValidationFlags::all(),
        naga::valid::Capabilities::all(),
    )
    .validate(&module)
    .map_err(|e| fail(format!("{e:?}")))?;
    if !entry.is_empty() && !module.entry_points.iter().any(|ep| ep.name == entry) {
        return Err(fail("no such entry point".into()));
    }
    Ok(module)
}
