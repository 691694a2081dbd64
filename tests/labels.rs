mod common;

use ardup_gpu::labels::clip::Clip;
use ardup_gpu::labels::io;
use ardup_gpu::labels::score::agreement;
use ardup_gpu::labels::track::GpuLabeller;
use ardup_gpu::labels::{label_batch, label_clip, LabelConfig};
use ardup_gpu::sim::dataset::demonstrate;
use ardup_gpu::sim::rules::Rules;
use ardup_gpu::sim::tasks::{resolve, Split, TaskId};
use std::path::Path;

// End to end on one generated pick-and-place (put-block-in-bowl, 32 px to stay fast in debug):
// the pipeline runs, writes nothing wrong, and its mask never covers the arm's border pixels.
#[test]
fn end_to_end_on_generated_episode() {
    let task = resolve("put-block-in-bowl-seen-colors").unwrap().0[0];
    let (eps, _) = demonstrate(task, Split::Train, 3, 32, Rules::Strict).unwrap();
    let ep = &eps[0];
    let clip = Clip::from_episode(Path::new("mem"), ep).unwrap();
    let mut lab = GpuLabeller::new(common::gpu());
    let cfg = LabelConfig { grid: 16, tau: 2.0 };
    let l = label_clip(&mut lab, &clip, &cfg, None, None).unwrap();
    assert_eq!(l.mask.len(), 32 * 32);
    assert_eq!(l.tracks.n, 256);
    // Bottom-row pixels are where the arm enters; the mask must not claim them.
    assert!(l.mask[31 * 32..].iter().all(|&m| m == 0));
    let a = agreement(&l.mask, &ep.active_mask);
    assert!((0.0..=1.0).contains(&a.iou));
    let o = io::active_image(&clip, &l.mask);
    for (k, &m) in l.mask.iter().enumerate() {
        let want = if m != 0 {
            &clip.frame(0)[3 * k..3 * k + 3]
        } else {
            &[255u8, 255, 255][..]
        };
        assert_eq!(
            &o[3 * k..3 * k + 3],
            want,
            "o = x0*M + white*(1-M) at pixel {k}"
        );
    }
}

#[test]
fn one_frame_clip_is_an_error_naming_the_file() {
    let err = Clip::new(Path::new("ep-a.safetensors"), vec![0; 12], 1, 2, 2).unwrap_err();
    assert!(err.to_string().contains("ep-a.safetensors"), "{err}");
    let err = Clip::new(Path::new("ep-b.safetensors"), vec![0; 13], 2, 1, 2).unwrap_err();
    assert!(err.to_string().contains("ep-b.safetensors"), "{err}");
}

#[test]
fn scores_count_empty_as_perfect_and_disjoint_as_zero() {
    assert_eq!(agreement(&[0, 0], &[0, 0]).iou, 1.0);
    assert_eq!(agreement(&[1, 0], &[0, 1]).iou, 0.0);
    let a = agreement(&[1, 1, 0, 0], &[1, 0, 1, 0]);
    assert!((a.iou - 1.0 / 3.0).abs() < 1e-12 && a.precision == 0.5 && a.recall == 0.5);
}

/// Mean IoU against the simulator's masks over the first clips of two seeds of `task` at the
/// suite's 64 px; every clip must find something.
fn mean_iou(task: &str, seeds: [u64; 2]) -> (f64, Vec<f64>) {
    let task = resolve(task).unwrap().0[0];
    let mut lab = GpuLabeller::new(common::gpu());
    let cfg = LabelConfig { grid: 30, tau: 2.0 };
    let mut ious = Vec::new();
    for seed in seeds {
        let (eps, _) = demonstrate(task, Split::Train, seed, 64, Rules::Strict).unwrap();
        for ep in eps.iter().take(2) {
            let clip = Clip::from_episode(Path::new("mem"), ep).unwrap();
            let l = label_clip(&mut lab, &clip, &cfg, None, None).unwrap();
            assert!(
                !l.is_empty(),
                "seed {seed} step {}: empty mask",
                ep.meta.step
            );
            ious.push(agreement(&l.mask, &ep.active_mask).iou);
        }
    }
    (ious.iter().sum::<f64>() / ious.len() as f64, ious)
}

// Quality floors at the suite's 64 px on the two families that were weakest. Put-block-in-bowl
// clips measure 0.865 now and scored 0.43 when the bowls' shading regions were claimed with the
// block; towers-of-hanoi clips measure 0.642 (three near 0.85, one at 0: the mask lands on the
// wrong ring) and scored about 0.3 when moves to the next peg fell under tau. Floors sit 0.1
// below what is measured, so either regression fails them.
#[test]
fn end_to_end_quality_floor_on_put_block_in_bowl() {
    let (mean, ious) = mean_iou("put-block-in-bowl-seen-colors", [5, 6]);
    assert!(mean >= 0.76, "mean IoU {mean:.3} over {ious:?}");
}

#[test]
fn end_to_end_quality_floor_on_towers_of_hanoi() {
    let (mean, ious) = mean_iou("towers-of-hanoi-seq-seen-colors", [5, 6]);
    assert!(mean >= 0.54, "mean IoU {mean:.3} over {ious:?}");
}

// Batching is only a speed-up: labelling several generated clips in one GPU batch gives exactly
// what labelling each alone gives, and a batch mixing clip sizes is an error, not a panic.
#[test]
fn batch_labels_equal_single_labels() {
    let task = resolve("stack-block-pyramid-seq-seen-colors").unwrap().0[0];
    let (eps, _) = demonstrate(task, Split::Train, 2, 32, Rules::Strict).unwrap();
    let clips: Vec<Clip> = eps
        .iter()
        .take(3)
        .map(|ep| Clip::from_episode(Path::new("mem"), ep).unwrap())
        .collect();
    let mut lab = GpuLabeller::new(common::gpu());
    let cfg = LabelConfig { grid: 20, tau: 2.0 };
    let refs: Vec<&Clip> = clips.iter().collect();
    let batch = label_batch(&mut lab, &refs, &cfg).unwrap();
    assert_eq!(batch.len(), clips.len());
    for (clip, b) in clips.iter().zip(&batch) {
        let one = label_clip(&mut lab, clip, &cfg, None, None).unwrap();
        assert_eq!(one.mask, b.mask);
        assert_eq!(one.tracks, b.tracks);
    }
    let (small, _) = demonstrate(task, Split::Train, 2, 16, Rules::Strict).unwrap();
    let other = Clip::from_episode(Path::new("mem"), &small[0]).unwrap();
    let err = label_batch(&mut lab, &[&clips[0], &other], &cfg).unwrap_err();
    assert!(err.to_string().contains("share a shape"), "{err}");
}

/// `label --out DIR` writes the masks and region images there, not beside the episodes (a
/// read-only dataset can be labelled); `--shard I/N` labels a disjoint share of the clips.
#[test]
fn label_writes_into_out_instead_of_the_dataset() {
    use ardup_gpu::sim::dataset::{collect, CollectSpec};
    let data = common::Scratch::dir("labels-out-data");
    let out = common::Scratch::dir("labels-out-masks");
    let spec = CollectSpec {
        suite: "block-insertion",
        tasks: vec![TaskId::parse("block-insertion").unwrap()],
        split: Split::Train,
        instances: 2,
        seed: 0,
        size: 32,
        rules: Rules::Strict,
        shard: ardup_gpu::shard::Shard::WHOLE,
        instructions: Default::default(),
        out: &data,
    };
    let index = collect(&spec, &mut |_| {}).unwrap();
    let mask = |stem: &str| out.join(format!("{stem}.mask.png"));
    let stems: Vec<&str> = index
        .files
        .iter()
        .map(|f| f.trim_end_matches(".safetensors"))
        .collect();
    for (shard, done) in [("1/2", [true, false]), ("2/2", [true, true])] {
        let o = std::process::Command::new(env!("CARGO_BIN_EXE_ardup-gpu"))
            .args([
                "label",
                data.to_str().unwrap(),
                "--out",
                out.to_str().unwrap(),
            ])
            .args(["--shard", shard])
            .output()
            .unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        for (stem, want) in stems.iter().zip(done) {
            assert_eq!(mask(stem).is_file(), want, "after shard {shard}: {stem}");
        }
    }
    assert!(out.join(format!("{}.active.png", stems[0])).is_file());
    assert!(!data.join(format!("{}.mask.png", stems[0])).exists());
}
