//! Registers every `shaders/*.wgsl` file and every `shaders/include/*.wgsl` snippet: generates
//! the sorted tables `SHADERS` and `INCLUDES` with the sources embedded by `include_str!`.

use std::{env, fs, path::Path};

fn main() {
    // The `blas` feature's baseline links the system OpenBLAS directly: openblas-src's build
    // helper does not compile against the ureq version this lockfile resolves.
    if env::var_os("CARGO_FEATURE_BLAS").is_some() {
        println!("cargo:rustc-link-lib=openblas");
    }
    register_shaders();
}

fn register_shaders() {
    let root = Path::new(&env::var("CARGO_MANIFEST_DIR").expect("cargo sets it")).join("shaders");
    let mut out = String::from(
        "// (file stem, source) of every `shaders/*.wgsl`, sorted.\npub const SHADERS: &[(&str, &str)] = &[\n",
    );
    for s in wgsl_stems(&root) {
        out.push_str(&format!(
            "    ({s:?}, include_str!(concat!(env!(\"CARGO_MANIFEST_DIR\"), \"/shaders/{s}.wgsl\"))),\n"
        ));
    }
    // Snippets are not shaders: they are only spliced into the files that `#include` them.
    out.push_str(
        "];\n// (file name, source) of every `shaders/include/*.wgsl` snippet, sorted.\npub const INCLUDES: &[(&str, &str)] = &[\n",
    );
    for s in wgsl_stems(&root.join("include")) {
        out.push_str(&format!(
            "    (\"{s}.wgsl\", include_str!(concat!(env!(\"CARGO_MANIFEST_DIR\"), \"/shaders/include/{s}.wgsl\"))),\n"
        ));
    }
    out.push_str("];\n");
    let dest = Path::new(&env::var("OUT_DIR").expect("cargo sets it")).join("shaders.rs");
    fs::write(dest, out).expect("write generated shader table");
}

/// Sorted stems of the `.wgsl` files directly in `dir` (none if it does not exist).
fn wgsl_stems(dir: &Path) -> Vec<String> {
    println!("cargo:rerun-if-changed={}", dir.display());
    let Ok(entries) = fs::read_dir(dir) else {
        return Vec::new();
    };
    let mut stems: Vec<String> = entries
        .filter_map(|e| e.ok())
        .map(|e| e.path())
        .filter(|p| p.is_file() && p.extension().is_some_and(|x| x == "wgsl"))
        .map(|p| {
            println!("cargo:rerun-if-changed={}", p.display());
            p.file_stem()
                .expect("a file name")
                .to_string_lossy()
                .into_owned()
        })
        .collect();
    stems.sort();
    stems
}
