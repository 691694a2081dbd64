//! Storage dtypes, below both the device layer (pipelines and shaders are specialised by dtype)
//! and the tensors that carry one.

#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, serde::Serialize)]
pub enum DType {
    F32,
    F16,
    /// Integer storage for indices (token ids, gather positions). Host values are f32 holding
    /// integers, exact below 2^24.
    U32,
}

impl DType {
    pub fn size(self) -> usize {
        match self {
            DType::F32 | DType::U32 => 4,
            DType::F16 => 2,
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            DType::F32 => "f32",
            DType::F16 => "f16",
            DType::U32 => "u32",
        }
    }
}
