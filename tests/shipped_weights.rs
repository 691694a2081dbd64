//! The trained default weights that ship in weights/ do their job in this engine: each file
//! opens with its metadata, and runs on held-out simulator scenes within the figures its
//! training report gives (weights/README.md).

mod common;

use std::path::{Path, PathBuf};

use ardup_gpu::models::vae::{Vae, VaeOptions};
use ardup_gpu::models::WeightFile;
use ardup_gpu::pipeline::models::VAE_FILE;
use ardup_gpu::pipeline::{image_to_tensor, tensor_to_rgb};
use ardup_gpu::sim::env::Env;
use ardup_gpu::sim::tasks::{Split, TEST_SUITE};
use common::gpu;

/// Side of the frames the default models were trained on (`sim collect --size 64`).
const SIZE: usize = 64;

fn shipped(file: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("weights")
        .join(file)
}

#[test]
fn shipped_vae_is_f16_with_its_training_metadata() {
    let w = WeightFile::open(shipped(VAE_FILE)).unwrap_or_else(|e| panic!("{e}"));
    let m = w.meta();
    assert_eq!(m.component.as_deref(), Some("vae"));
    assert_eq!(m.dtype.as_deref(), Some("f16"));
    let scale = m.config.as_ref().expect("config")["scaling_factor"]
        .as_f64()
        .expect("scaling_factor");
    // Trained at unit latent scale, then set to 1/std of the latents: not the SD default 0.18215.
    assert!((scale - 0.18215).abs() > 0.05 && scale > 0.0, "{scale}");
}

#[test]
fn shipped_vae_reconstructs_held_out_scenes() {
    let vae = Vae::open(shipped(VAE_FILE), VaeOptions::default()).unwrap_or_else(|e| panic!("{e}"));
    for (i, task) in TEST_SUITE.iter().enumerate() {
        let env = Env::reset(*task, Split::Test, 10_000 + i as u64).expect("scene");
        let frame = env.observe(SIZE).image;
        let x = image_to_tensor(frame.width, frame.height, &frame.data).unwrap();
        let z = vae.encode(gpu(), &x).unwrap();
        assert_eq!(z.shape, [1, 4, SIZE / 4, SIZE / 4]);
        let rec = tensor_to_rgb(&vae.decode(gpu(), &z).unwrap(), 0);
        let l1 = rec
            .iter()
            .zip(&frame.data)
            .map(|(a, b)| (*a as f64 - *b as f64).abs())
            .sum::<f64>()
            / rec.len() as f64;
        eprintln!("{}: reconstruction L1 {l1:.2} levels", task.name());
        // Training report: 1.73 levels mean |error| on validation frames of the training
        // tasks; these held-out first frames measured 4.20 (put-block-in-bowl), 1.86 (packing
        // unseen objects) and 2.36 (packing pairs, unseen colours). An untrained or
        // mis-loaded VAE is off by tens of levels.
        assert!(
            l1 < 8.0,
            "{}: reconstruction L1 {l1:.2} levels",
            task.name()
        );
    }
}
