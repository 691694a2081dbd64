//! Registers every `shaders/*.wgsl` file: generates `SHADERS`, a sorted table of
//! (file stem, source) with the sources embedded by `include_str!`.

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
    let dir = Path::new(&env::var("CARGO_MANIFEST_DIR").expect("cargo sets it")).join("shaders");
    println!("cargo:rerun-if-changed={}", dir.display());
    let mut stems: Vec<String> = fs::read_dir(&dir)
        .expect("shaders/ exists")
        .filter_map(|e| e.ok())
        .map(|e| e.path())
        .filter(|p| p.extension().is_some_and(|x| x == "wgsl"))
        .map(|p| {
            println!("cargo:rerun-if-changed={}", p.display());
            p.file_stem()
                .expect("a file name")
                .to_string_lossy()
                .into_owned()
        })
        .collect();
    stems.sort();
    let mut out = String::from("pub const SHADERS: &[(&str, &str)] = &[\n");
    for s in &stems {
        out.push_str(&format!(
            "    ({s:?}, include_str!(concat!(env!(\"CARGO_MANIFEST_DIR\"), \"/shaders/{s}.wgsl\"))),\n"
        ));
    }
    out.push_str("];\n");
    let dest = Path::new(&env::var("OUT_DIR").expect("cargo sets it")).join("shaders.rs");
    fs::write(dest, out).expect("write generated shader table");
}
