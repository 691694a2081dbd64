//! Latent IDM against the PyTorch reference (tests/fixtures/idm, python/ardup_ref/idm.py).
mod common;

use ardup_gpu::models::idm::{action_inputs, IdmTarget, LatentIdm, ToolPose};
use ardup_gpu::models::weights::WeightFile;
use ardup_gpu::tensor::{DType, HostTensor};
use common::{assert_close, gpu};

const DIR: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/fixtures/idm");

fn io() -> WeightFile {
    WeightFile::open(format!("{DIR}/io.safetensors")).unwrap()
}

/// Max abs error and max relative error |a-b| / max(|b|, 1e-3) (the fixtures README metric).
fn errors(got: &HostTensor, want: &HostTensor) -> (f32, f32) {
    let mut worst = (0.0f32, 0.0f32);
    for (a, b) in got.data.iter().zip(&want.data) {
        let d = (a - b).abs();
        worst.0 = worst.0.max(d);
        worst.1 = worst.1.max(d / b.abs().max(1e-3));
    }
    worst
}

fn run(weights: &str, dtype: DType) -> (HostTensor, HostTensor) {
    let g = gpu();
    let idm = LatentIdm::open(g, format!("{DIR}/{weights}"), dtype).unwrap();
    let z = io().tensor("input.z_pair").unwrap();
    idm.predict(g, &z).unwrap()
}

#[test]
fn parity_idm() {
    let io = io();
    let (norm, action) = run("weights.safetensors", DType::F32);
    let want_norm = io.tensor("output.action_norm").unwrap();
    let want = io.tensor("output.action").unwrap();
    let (abs, rel) = errors(&action, &want);
    let (nabs, nrel) = errors(&norm, &want_norm);
    eprintln!("parity_idm f32 weights: action max abs {abs:.3e} rel {rel:.3e}; action_norm abs {nabs:.3e} rel {nrel:.3e}");
    // f32 weights and arithmetic; the only differences are summation orders in the convs, GN
    // statistics and the 512-long head dot product: the README's conv-net bound.
    assert_close(&norm, &want_norm, 1e-4, 1e-3, "action_norm");
    assert_close(&action, &want, 1e-4, 1e-3, "action");
}

#[test]
fn parity_idm_f16_weights() {
    let io = io();
    let (_, action) = run("weights_f16.safetensors", DType::F32);
    let want = io.tensor("output.action_f16w").unwrap();
    let (abs, rel) = errors(&action, &want);
    eprintln!("parity_idm f16 weights (f32 storage): action max abs {abs:.3e} rel {rel:.3e}");
    // The fixture was computed in f32 from the same f16-rounded weights, so the f32 bound holds.
    assert_close(&action, &want, 1e-4, 1e-3, "action (f16 weights)");
}

#[test]
fn parity_idm_f16_storage() {
    if !common::dtypes().contains(&DType::F16) {
        return;
    }
    let io = io();
    let (norm, action) = run("weights_f16.safetensors", DType::F16);
    let want_norm = io.tensor("output.action_norm").unwrap();
    let want = io.tensor("output.action_f16w").unwrap();
    let (abs, rel) = errors(&action, &want);
    eprintln!("parity_idm f16 storage: action max abs {abs:.3e} rel {rel:.3e}");
    // Every activation is rounded to f16 (2^-11 relative) between ~10 layers, so errors of a
    // few 1e-3 of the output scale accumulate; 2e-2 of the largest |y| bounds them with margin.
    let scale = want_norm.data.iter().fold(0.0f32, |m, v| m.max(v.abs()));
    assert_close(
        &norm,
        &want_norm,
        2e-2 * scale,
        1e-2,
        "action_norm (f16 storage)",
    );
}

#[test]
fn idm_pairs_adjacent_frames() {
    let g = gpu();
    let idm = LatentIdm::open(g, format!("{DIR}/weights.safetensors"), DType::F32).unwrap();
    let z = io().tensor("input.z_pair").unwrap();
    // A clip [z0, z1, z0]: action 0 is the pair (z0, z1) of fixture sample 0.
    let frame = z.numel() / 6;
    let mut clip = z.data[..2 * frame].to_vec();
    clip.extend_from_slice(&z.data[..frame]);
    let clip = HostTensor::new([3, 4, 8, 8], clip).unwrap();
    let actions = idm.plan_actions(g, &clip, &[0.0; 6]).unwrap();
    assert_eq!(actions.shape, vec![2, 7]);
    let want = io().tensor("output.action").unwrap();
    let first = HostTensor::new([7], actions.data[..7].to_vec()).unwrap();
    let want0 = HostTensor::new([7], want.data[..7].to_vec()).unwrap();
    // Same f32 computation as parity_idm on the same pair.
    assert_close(&first, &want0, 1e-4, 1e-3, "clip action 0");
    let pairs = action_inputs(&clip, false).unwrap();
    assert_eq!(
        &pairs.data[2 * frame..3 * frame],
        &clip.data[frame..2 * frame]
    );
}

#[test]
fn idm_rejects_bad_inputs() {
    let g = gpu();
    let idm = LatentIdm::open(g, format!("{DIR}/weights.safetensors"), DType::F32).unwrap();
    let wrong_size = HostTensor::zeros([1, 2, 4, 6, 8]);
    let e = idm.predict(g, &wrong_size).unwrap_err().to_string();
    assert!(
        e.contains("[B >= 1, 2, 4, 8, 8]") && e.contains("[1, 2, 4, 6, 8]"),
        "{e}"
    );
    let one_frame = HostTensor::zeros([1, 4, 8, 8]);
    let e = idm
        .plan_actions(g, &one_frame, &[0.0; 6])
        .unwrap_err()
        .to_string();
    assert!(e.contains("T >= 2"), "{e}");
    // A file of another architecture is refused by name.
    let t5 = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/tests/fixtures/text_t5/weights.safetensors"
    );
    let e = LatentIdm::open(g, t5, DType::F32).unwrap_err().to_string();
    assert!(e.contains("latent_idm") && e.contains("t5_encoder"), "{e}");
}

/// A pose fixture's `input.clip` [T, C, H, W] and `input.start_pose`.
fn clip_and_start(io: &WeightFile) -> (HostTensor, ToolPose) {
    let start = io.tensor("input.start_pose").unwrap().data;
    (io.tensor("input.clip").unwrap(), start.try_into().unwrap())
}

/// A pose-target IDM's actions against PyTorch's `plan_actions` from the same start pose.
#[test]
fn pose_target_idm_plans_the_same_actions_as_pytorch() {
    let g = gpu();
    let dir = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/fixtures/idm_pose");
    let idm = LatentIdm::open(g, format!("{dir}/weights.safetensors"), DType::F32).unwrap();
    assert_eq!(idm.config.target, IdmTarget::Pose);
    let io = WeightFile::open(format!("{dir}/io.safetensors")).unwrap();
    let (clip, start) = clip_and_start(&io);
    let (_, poses) = idm
        .predict(g, &action_inputs(&clip, false).unwrap())
        .unwrap();
    assert_close(
        &poses,
        &io.tensor("output.pose").unwrap(),
        1e-4,
        1e-3,
        "poses",
    );
    let actions = idm.plan_actions(g, &clip, &start).unwrap();
    let want = io.tensor("output.actions").unwrap();
    assert_close(&actions, &want, 1e-4, 1e-3, "actions");
    // The start pose moves only the first action.
    let other = idm.plan_actions(g, &clip, &[0.0; 6]).unwrap();
    assert!((other.data[0] - actions.data[0] - start[0]).abs() < 1e-5);
    assert_eq!(other.data[7..], actions.data[7..]);
}

/// Keypoints (spatial soft-argmax on stage 0) and a suction logit, on an odd 7x9 latent: the
/// network's outputs, its keypoints and the planned actions (suction exactly 0 or 1) against
/// PyTorch.
#[test]
fn keypoint_idm_with_suction_logit_matches_pytorch() {
    use ardup_gpu::models::idm::SuctionOutput;
    let g = gpu();
    let dir = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/fixtures/idm_keypoints");
    let idm = LatentIdm::open(g, format!("{dir}/weights.safetensors"), DType::F32).unwrap();
    assert_eq!(idm.config.keypoints, 5);
    assert_eq!(idm.config.suction, SuctionOutput::Logit);
    let io = WeightFile::open(format!("{dir}/io.safetensors")).unwrap();
    let (clip, start) = clip_and_start(&io);
    let (norm, _) = idm
        .predict(g, &action_inputs(&clip, false).unwrap())
        .unwrap();
    let want_norm = io.tensor("output.action_norm").unwrap();
    let (abs, rel) = errors(&norm, &want_norm);
    eprintln!("keypoint idm f32: action_norm max abs {abs:.3e} rel {rel:.3e}");
    assert_close(&norm, &want_norm, 1e-4, 1e-3, "action_norm");
    let actions = idm.plan_actions(g, &clip, &start).unwrap();
    let want = io.tensor("output.actions").unwrap();
    assert_close(&actions, &want, 1e-4, 1e-3, "actions");
    let suction: Vec<f32> = actions.data.chunks(7).map(|a| a[6]).collect();
    assert!(suction.iter().all(|&s| s == 0.0 || s == 1.0), "{suction:?}");
    // The logits straddle 0 in this fixture, so both commands occur.
    assert!(
        suction.contains(&0.0) && suction.contains(&1.0),
        "{suction:?}"
    );
}

/// An IDM that reads RGB frames (config `input` "frames", 3 channels at 16 px, three stages,
/// keypoints) against PyTorch on the same pairs.
#[test]
fn frame_idm_matches_pytorch() {
    use ardup_gpu::models::idm::IdmInput;
    let g = gpu();
    let dir = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/fixtures/idm_frames");
    let idm = LatentIdm::open(g, format!("{dir}/weights.safetensors"), DType::F32).unwrap();
    assert_eq!(idm.config.input, IdmInput::Frames);
    assert_eq!(
        (idm.config.latent_channels, idm.config.latent_size),
        (3, [16, 16])
    );
    let io = WeightFile::open(format!("{dir}/io.safetensors")).unwrap();
    let (norm, action) = idm.predict(g, &io.tensor("input.z_pair").unwrap()).unwrap();
    let (abs, rel) = errors(&norm, &io.tensor("output.action_norm").unwrap());
    eprintln!("frame idm f32: action_norm max abs {abs:.3e} rel {rel:.3e}");
    assert_close(
        &norm,
        &io.tensor("output.action_norm").unwrap(),
        1e-4,
        1e-3,
        "action_norm",
    );
    // The pose columns; the suction logit's reading is the pose fixtures' subject.
    let pose = |t: &HostTensor| {
        let data = t.data.chunks(7).flat_map(|r| r[..6].to_vec()).collect();
        HostTensor::new([t.numel() / 7, 6], data).unwrap()
    };
    let want = io.tensor("output.action").unwrap();
    assert_close(&pose(&action), &pose(&want), 1e-4, 1e-3, "pose");
}

/// A frame IDM whose stem also reads the clip's first frame: the network on PyTorch's (x0, t,
/// t+1) triples, the triples `action_inputs` builds from the clip, and the actions decoded
/// from the start pose, all against PyTorch.
#[test]
fn first_frame_idm_reads_x0_beside_each_pair_as_pytorch_does() {
    let g = gpu();
    let dir = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/tests/fixtures/idm_first_frame"
    );
    let idm = LatentIdm::open(g, format!("{dir}/weights.safetensors"), DType::F32).unwrap();
    assert!(idm.config.first_frame);
    assert_eq!(idm.config.frames_in(), 3);
    let io = WeightFile::open(format!("{dir}/io.safetensors")).unwrap();
    let (clip, start) = clip_and_start(&io);
    let triples = action_inputs(&clip, true).unwrap();
    assert_eq!(triples.shape, [6, 3, 3, 16, 16]);
    assert_eq!(triples.data, io.tensor("input.z_pair").unwrap().data);
    let (norm, _) = idm.predict(g, &triples).unwrap();
    let want_norm = io.tensor("output.action_norm").unwrap();
    let (abs, rel) = errors(&norm, &want_norm);
    eprintln!("first-frame idm f32: action_norm max abs {abs:.3e} rel {rel:.3e}");
    assert_close(&norm, &want_norm, 1e-4, 1e-3, "action_norm");
    let actions = idm.plan_actions(g, &clip, &start).unwrap();
    assert_close(
        &actions,
        &io.tensor("output.actions").unwrap(),
        1e-4,
        1e-3,
        "actions",
    );
    // Pairs alone are refused, naming the three frames it reads.
    let e = idm
        .predict(g, &action_inputs(&clip, false).unwrap())
        .unwrap_err()
        .to_string();
    assert!(e.contains("expected [B >= 1, 3, 3, 16, 16]"), "{e}");
}
