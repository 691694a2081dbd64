use std::collections::HashMap;
use std::sync::Arc;

/// Recycles storage buffers by exact (rounded) size, so repeated graph compiles and eager op
/// calls do not pay buffer creation each time. Bounded: beyond `max_retained_bytes` buffers are
/// dropped instead of kept. The pool only keeps and hands back buffers; the device that owns it
/// creates them (`Gpu::pooled_buffer`).
#[derive(Debug)]
pub struct BufferPool {
    free: HashMap<u64, Vec<Arc<wgpu::Buffer>>>,
    retained_bytes: u64,
    pub max_retained_bytes: u64,
}

impl Default for BufferPool {
    fn default() -> Self {
        BufferPool {
            free: HashMap::new(),
            retained_bytes: 0,
            max_retained_bytes: 512 << 20,
        }
    }
}

/// Size classes: 256-byte granularity up to 64 KiB, then steps of 1/8 of the largest power of two
/// not above the size, so reuse wastes at most 12.5 %.
fn size_class(bytes: u64) -> u64 {
    let b = bytes.max(256);
    if b <= 65536 {
        return b.div_ceil(256) * 256;
    }
    let step = (1u64 << (63 - b.leading_zeros())) / 8;
    b.div_ceil(step) * step
}

impl BufferPool {
    pub fn retained_bytes(&self) -> u64 {
        self.retained_bytes
    }

    /// A free buffer of the size class of `bytes`; when none is free, the class to create one of.
    pub(crate) fn take(&mut self, bytes: u64) -> Result<Arc<wgpu::Buffer>, u64> {
        let class = size_class(bytes);
        match self.free.get_mut(&class).and_then(|v| v.pop()) {
            Some(buf) => {
                self.retained_bytes -= class;
                Ok(buf)
            }
            None => Err(class),
        }
    }

    /// Keeps `buffer` for reuse, unless something else still holds it, its size is no class, or
    /// the pool is full.
    pub(crate) fn keep(&mut self, buffer: Arc<wgpu::Buffer>) {
        if Arc::strong_count(&buffer) != 1 {
            return;
        }
        let class = buffer.size();
        if class != size_class(class) {
            return;
        }
        if self.retained_bytes + class > self.max_retained_bytes {
            return;
        }
        self.retained_bytes += class;
        self.free.entry(class).or_default().push(buffer);
    }
}

#[cfg(test)]
mod tests {
    use super::size_class;

    #[test]
    fn size_classes_cover_and_bound_waste() {
        for bytes in [
            1u64,
            255,
            256,
            257,
            65536,
            65537,
            1 << 20,
            (1 << 20) + 1,
            3 << 27,
        ] {
            let c = size_class(bytes);
            assert!(c >= bytes);
            assert!(
                c as f64 <= (bytes.max(256) as f64) * 1.13 + 256.0,
                "{bytes} -> {c}"
            );
            assert_eq!(size_class(c), c, "classes are fixed points");
        }
    }
}
