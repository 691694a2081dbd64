//! Where Mesa keeps the machine code of compiled shaders, so a first run can say why it waits.
//!
//! lavapipe turns each kernel into machine code with LLVM when it is first dispatched (for every
//! new set of the uniform values it inlines), and Mesa's disk cache keeps the result for later
//! processes. On a machine whose cache is empty the first plan spends most of its time there.

use std::path::{Path, PathBuf};

/// What is known of Mesa's shader cache for this process.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum ShaderCache {
    /// `MESA_SHADER_CACHE_DISABLE` is set: every process compiles every kernel.
    Disabled,
    /// The cache folder holds no compiled shader yet (missing or empty).
    Empty(PathBuf),
    /// The cache folder holds compiled shaders (perhaps not all this run needs).
    Filled(PathBuf),
}

/// Mesa's cache folder as Mesa 22-24 choose it: `MESA_SHADER_CACHE_DIR`, else
/// `XDG_CACHE_HOME`, else `~/.cache`, each with `mesa_shader_cache` appended.
pub fn mesa_shader_cache() -> Option<ShaderCache> {
    let env = |k: &str| std::env::var_os(k).filter(|v| !v.is_empty());
    if env("MESA_SHADER_CACHE_DISABLE").is_some_and(|v| v != "false" && v != "0") {
        return Some(ShaderCache::Disabled);
    }
    let base = env("MESA_SHADER_CACHE_DIR")
        .or_else(|| env("XDG_CACHE_HOME"))
        .map(PathBuf::from)
        .or_else(|| env("HOME").map(|h| Path::new(&h).join(".cache")))?;
    let dir = base.join("mesa_shader_cache");
    Some(if holds_a_file(&dir) {
        ShaderCache::Filled(dir)
    } else {
        ShaderCache::Empty(dir)
    })
}

/// Whether `dir` or one of its subfolders (Mesa's layout is two levels deep) holds a file.
fn holds_a_file(dir: &Path) -> bool {
    let Ok(entries) = std::fs::read_dir(dir) else {
        return false;
    };
    entries.flatten().any(|e| match e.file_type() {
        Ok(t) if t.is_file() => true,
        Ok(t) if t.is_dir() => std::fs::read_dir(e.path())
            .map(|mut sub| sub.any(|f| f.is_ok_and(|f| f.path().is_file())))
            .unwrap_or(false),
        _ => false,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_folder_counts_as_filled_only_with_a_file_in_it() {
        let root = std::env::temp_dir().join(format!("ardup-cache-test-{}", std::process::id()));
        let sub = root.join("ab");
        std::fs::create_dir_all(&sub).unwrap();
        assert!(
            !holds_a_file(&root),
            "an empty subfolder is no cached shader"
        );
        std::fs::write(sub.join("cdef"), b"x").unwrap();
        assert!(holds_a_file(&root));
        assert!(!holds_a_file(&root.join("missing")));
        std::fs::remove_dir_all(&root).unwrap();
    }
}
