//! The trained default weights that ship in weights/ do their job in this engine: each file
//! opens with its metadata, and runs on held-out simulator scenes within the figures its
//! training report gives (weights/README.md).

mod common;
mod fixture;

use std::path::{Path, PathBuf};

use ardup_gpu::eval::episodes::{run_episodes, EpisodeSpec};
use ardup_gpu::eval::{self, EvalRequest, Row, Variant};
use ardup_gpu::models::idm::{IdmConfig, IdmInput, LatentIdm, SuctionOutput};
use ardup_gpu::models::unet::UNet;
use ardup_gpu::models::vae::{Vae, VaeOptions};
use ardup_gpu::models::WeightFile;
use ardup_gpu::ops::{self, turn_match::TurnMatch};
use ardup_gpu::pipeline::batch::round_to_image_levels;
use ardup_gpu::pipeline::models::DefaultConfigs;
use ardup_gpu::pipeline::models::{
    ACTIVE_REGION_FILE, IDM_FILE, PLANNER_FILE, PLANNER_NO_AR_FILE, VAE_FILE,
};
use ardup_gpu::pipeline::{image_to_tensor, tensor_to_rgb, PlanOptions};
use ardup_gpu::sim::dataset::demonstrate;
use ardup_gpu::sim::env::{Action, Env};
use ardup_gpu::sim::primitive::PickPlace;
use ardup_gpu::sim::rules::Rules;
use ardup_gpu::sim::tasks::{Split, TEST_SUITE};
use ardup_gpu::sim::world::{HOME_POSE, TABLE};
use ardup_gpu::tensor::{DType, HostTensor};
use common::gpu;
use fixture::{errors, Fixture};

/// Side of the frames the default models were trained on (`sim collect --size 64`).
const SIZE: usize = 64;

/// Mean |IDM action - oracle action| / dataset std that the shipped IDM must stay under on the
/// held-out demonstrations (see the test for the measured values).
const IDM_LIMIT: f32 = 0.2;

/// Median tool-tip error (mm) at the grasps and releases of the held-out demonstrations (see the
/// test for the measured values); every one of those events must get the right suction command.
const TIP_LIMIT_MM: f32 = 8.0;
const PICK_PLACE_TIP_LIMIT_MM: f32 = 7.5;
/// Indices of the actions that end at the grasp (suction on) and at the release (suction off).
const GRASP: usize = 1;
const RELEASE: usize = 4;

/// Std of each action dimension over the training clips (python/runs/idm/config.json), the
/// unit of the IDM check whatever the IDM predicts. Roll and pitch never move (the oracle's
/// suction cup points down) and are left out of the check.
const ACTION_STD: [f32; 7] = [0.0803, 0.1493, 0.1108, 0.0, 0.0, 0.4674, 0.5];

/// Task loss of the shipped planner's plans as a share of the mean action's (see the test).
const PLANNER_LIMIT: f64 = 0.85;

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
        let env = Env::reset(*task, Split::Test, 10_000 + i as u64, Rules::Strict).expect("scene");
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

#[test]
fn shipped_idm_is_f16_with_its_training_metadata() {
    let w = WeightFile::open(shipped(IDM_FILE)).unwrap_or_else(|e| panic!("{e}"));
    let m = w.meta();
    assert_eq!(m.component.as_deref(), Some("idm"));
    assert_eq!(m.dtype.as_deref(), Some("f16"));
    let cfg = IdmConfig::from_weights(&w).unwrap_or_else(|e| panic!("{e}"));
    let side = match cfg.input {
        IdmInput::Latents => SIZE / 4,
        IdmInput::Frames => SIZE,
    };
    assert_eq!(cfg.latent_size, [side, side]);
    // Pose statistics come from the training set: a real std per dimension, not a placeholder.
    // A suction logit is not normalised (its mean 0, std 1 leave it as the network gives it).
    assert_eq!(cfg.suction, SuctionOutput::Logit);
    let (suction, pose) = cfg.action_std.split_last().unwrap();
    assert!(
        pose.iter().all(|s| *s > 0.0 && *s != 1.0) && *suction == 1.0,
        "{:?}",
        cfg.action_std
    );
    assert_eq!(cfg.action_mean.last(), Some(&0.0));
}

/// The shipped IDM on oracle demonstrations of the held-out test tasks (every pick-and-place of
/// one instance per task), frames encoded by the shipped VAE (and for an IDM that reads frames,
/// decoded again at 8-bit levels after x0, as a plan gives them): mean |IDM action - oracle action|
/// / dataset std per task, where executing its actions from the start puts the tool tip at the
/// grasp and the release, and its suction at those two events.
#[test]
fn shipped_idm_recovers_oracle_actions_on_held_out_demonstrations() {
    let vae = Vae::open(shipped(VAE_FILE), VaeOptions::default()).unwrap_or_else(|e| panic!("{e}"));
    let idm =
        LatentIdm::open(gpu(), shipped(IDM_FILE), DType::F32).unwrap_or_else(|e| panic!("{e}"));
    let (mut tips, mut suction_wrong, mut events) = (Vec::new(), 0, 0);
    let mut primitive_tips = Vec::new();
    for (i, task) in TEST_SUITE.iter().enumerate() {
        let (episodes, _) =
            demonstrate(*task, Split::Test, 20_000 + i as u64, SIZE, Rules::Strict).expect("demo");
        let mut errs = Vec::new();
        for (n, ep) in episodes.iter().enumerate() {
            let frames: Vec<HostTensor> = (0..ep.actions.len() + 1)
                .map(|k| {
                    let f = ep.frame(k);
                    image_to_tensor(f.width, f.height, &f.data).unwrap()
                })
                .collect();
            let latents: Vec<f32> = frames
                .iter()
                .flat_map(|x| vae.encode(gpu(), x).unwrap().data)
                .collect();
            let mut z = HostTensor::new([frames.len(), 4, SIZE / 4, SIZE / 4], latents).unwrap();
            if idm.config.input == IdmInput::Frames {
                let mut seen = vae.decode(gpu(), &z).unwrap();
                round_to_image_levels(&mut seen.data);
                seen.data[..frames[0].numel()].copy_from_slice(&frames[0].data);
                z = seen;
            }
            let pred = idm
                .plan_actions(gpu(), &z, &HOME_POSE)
                .unwrap_or_else(|e| panic!("{e}"));
            let rows: Vec<&[f32]> = pred.data.chunks(7).collect();
            // What `--actions pick-place` (the default) executes: the primitive read from them.
            let frame_rows: [[f32; 7]; 6] = std::array::from_fn(|r| rows[r].try_into().unwrap());
            let primitive = PickPlace::from_actions(&HOME_POSE, &frame_rows).actions(&HOME_POSE);
            // The action error over the first pick-and-place, as measured since session 6.
            for (j, (gt, p)) in ep.actions.iter().flatten().zip(&pred.data).enumerate() {
                if n == 0 && ACTION_STD[j % 7] > 0.0 {
                    errs.push((gt - p).abs() / ACTION_STD[j % 7]);
                }
            }
            // Tip at the end of action GRASP (suction turns on) and RELEASE (turns off).
            for (k, on) in [(GRASP, 1.0), (RELEASE, 0.0)] {
                let at = |a: &dyn Fn(usize) -> [f32; 2]| {
                    (0..=k).fold([0.0f32; 2], |s, r| [s[0] + a(r)[0], s[1] + a(r)[1]])
                };
                let want = at(&|r| [ep.actions[r][0], ep.actions[r][1]]);
                let got = at(&|r| [rows[r][0], rows[r][1]]);
                tips.push(1000.0 * (want[0] - got[0]).hypot(want[1] - got[1]));
                let got = at(&|r| [primitive[r][0], primitive[r][1]]);
                primitive_tips.push(1000.0 * (want[0] - got[0]).hypot(want[1] - got[1]));
                // The command the simulator executes: on above one half (a logit IDM gives 0 or 1).
                suction_wrong += usize::from((rows[k][6] > 0.5) != (on > 0.5));
                events += 1;
            }
        }
        let err = errs.iter().sum::<f32>() / errs.len() as f32;
        eprintln!("{}: normalised action MAE {err:.3}", task.name());
        // Measured with the frame IDM (python/runs/idm_frames_rt_5x) over the moving dimensions
        // of the first clip: 0.110 (put-block-in-bowl), 0.161 (packing unseen objects), 0.086
        // (packing pairs, unseen colours); the latent IDM it replaced 0.229 / 0.206 / 0.074.
        // Predicting the dataset mean scores about 0.7 on validation clips
        // (train_check_planner.py), and a random or mis-loaded IDM does worse than that.
        assert!(
            err < IDM_LIMIT,
            "{}: normalised action MAE {err:.3}",
            task.name()
        );
    }
    let median = |mut v: Vec<f32>| {
        v.sort_by(f32::total_cmp);
        v[v.len() / 2]
    };
    let (events_tips, primitive) = (tips.len(), median(primitive_tips));
    let median = median(tips);
    eprintln!(
        "tip error at grasp and release: median {median:.1} mm over {events_tips} events \
         ({primitive:.1} mm executed as pick-place); suction wrong at {suction_wrong} of {events}"
    );
    // Measured: median 6.7 mm over the 12 events of these 6 clips (5.9 as pick-place), suction
    // right at all 12, for the frame IDM trained on VAE round trips of five times the data
    // (python/runs/idm_frames_rt_5x); the latent IDM before it (python/runs/idm_kpsym_5x) 8.9
    // (10.4), the session-12 IDM 13.3 (13.8), the one before it (python/runs/idm) 20.2 mm. On
    // the 1123 validation clips of the training tasks, as pick-place: 2.7 mm at the grasp, 3.3
    // at the release. A mis-loaded IDM misses by tens of centimetres.
    assert!(median < TIP_LIMIT_MM, "median tip error {median:.1} mm");
    assert!(
        primitive < PICK_PLACE_TIP_LIMIT_MM,
        "median tip error of the pick-place primitive {primitive:.1} mm"
    );
    assert_eq!(
        suction_wrong, 0,
        "suction wrong at {suction_wrong} of {events} grasp/release events"
    );
}

/// The turn match of `--actions pick-place-match` on held-out demonstrations: x0 as rendered,
/// the last frame through the shipped VAE (encoded, decoded, 8-bit levels) as a plan's decoded
/// frames are, the demonstration's own pick and place (the IDM reads them to about 3 mm).
#[test]
fn turn_match_reads_the_turn_of_held_out_demonstrations() {
    let vae = Vae::open(shipped(VAE_FILE), VaeOptions::default()).unwrap_or_else(|e| panic!("{e}"));
    let op = TurnMatch::for_size(SIZE);
    let wrap = |d: f32, k: u32| {
        let p = std::f32::consts::TAU / k as f32;
        ((d + p / 2.0).rem_euclid(p) - p / 2.0).abs().to_degrees()
    };
    let (mut matched, mut none) = (Vec::new(), Vec::new());
    for seed in 0..24u64 {
        let task = TEST_SUITE[1];
        let (episodes, _) =
            demonstrate(task, Split::Test, 30_000 + seed, SIZE, Rules::Cliport).expect("demo");
        for ep in &episodes {
            let k = match ep.meta.moved_symmetry.first() {
                Some(&k) if k > 0 => k,
                _ => continue,
            };
            let image = |f: usize| {
                let img = ep.frame(f);
                image_to_tensor(img.width, img.height, &img.data).unwrap()
            };
            let mut last = vae
                .decode(gpu(), &vae.encode(gpu(), &image(6)).unwrap())
                .unwrap();
            round_to_image_levels(&mut last.data);
            let rows: [[f32; 7]; 6] = ep.actions.clone().try_into().expect("six actions");
            let truth = PickPlace::from_actions(&HOME_POSE, &rows);
            let px = |v: f32| v / TABLE * SIZE as f32;
            let points = HostTensor::new(
                [1, 4],
                [truth.pick[0], truth.pick[1], truth.place[0], truth.place[1]]
                    .map(px)
                    .to_vec(),
            )
            .unwrap();
            let scores = ops::run_cpu(&op, &[&image(0), &last, &points]).unwrap();
            let read = op.best(&scores[0].data).unwrap_or(0.0);
            matched.push(wrap(read - truth.turn, k));
            none.push(wrap(truth.turn, k));
        }
    }
    let median = |mut v: Vec<f32>| {
        v.sort_by(f32::total_cmp);
        v[v.len() / 2]
    };
    let n = matched.len();
    let (matched, none) = (median(matched), median(none));
    eprintln!(
        "Pack Object turn: matched {matched:.1} deg median over {n} clips, no turn {none:.1}"
    );
    // Measured: 19.8 degrees median over 48 clips against 70.4 for reading no turn (most of
    // these objects have no symmetry); the IDM's own turn is no better than none (weights/README,
    // "Reading the turn"). A sign or axis slip in the match reads worse than none.
    assert!(n >= 40, "only {n} clips with a turn that shows");
    assert!(matched < 30.0, "median turn error {matched:.1} deg");
    assert!(
        matched < 0.5 * none,
        "{matched:.1} deg against {none:.1} for no turn"
    );
}

/// Each trained UNet's weights/ file and its golden output (`python/scripts/make_shipped_fixtures.py`:
/// PyTorch on the run's f32 weights).
const SHIPPED_UNETS: [(&str, &str); 3] = [
    (ACTIVE_REGION_FILE, "shipped/active_region.safetensors"),
    (PLANNER_FILE, "shipped/planner.safetensors"),
    (PLANNER_NO_AR_FILE, "shipped/planner_no_ar.safetensors"),
];

/// The UNet of `file` (f16 weights, f32 arithmetic as `plan` runs it) on the fixture's inputs.
fn shipped_unet_output(file: &WeightFile, io: &Fixture) -> HostTensor {
    let unet = UNet::load(gpu(), file, DType::F32).unwrap_or_else(|e| panic!("{e}"));
    let mut outputs = fixture::run_unet_on_inputs(gpu(), &unet, io, DType::F32);
    outputs.swap_remove(0).1
}

#[test]
fn shipped_unets_match_pytorch_on_their_run_weights() {
    for (file, fx) in SHIPPED_UNETS {
        let fx_path = fixture::path(fx);
        if !shipped(file).exists() {
            // Not trained yet: `plan` random-initialises it and README says so.
            assert!(!fx_path.exists(), "{fx} exists but weights/{file} does not");
            continue;
        }
        assert!(
            fx_path.exists(),
            "weights/{file} ships without {fx}: run python/scripts/make_shipped_fixtures.py"
        );
        let io = Fixture::open(fx);
        assert_eq!(io.meta["weights"], file, "{fx}");
        let w = WeightFile::open(shipped(file)).unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(w.meta().dtype.as_deref(), Some("f16"), "{file}");
        let want = io.get("output.y");
        let got = shipped_unet_output(&w, &io);
        let (abs, _) = errors(&got, &want);
        let peak = want.data.iter().fold(0.0f32, |m, v| m.max(v.abs()));
        eprintln!("{file}: max abs {abs:.3e} against PyTorch f32 (output peak {peak:.3})");
        // The f16 weights' rounding alone, as parity_unet's f16-weights case bounds it: 1 % of
        // the output's peak (measured about 0.1 % there). A mis-loaded or stale file is O(peak).
        assert!(
            abs <= 0.01 * peak,
            "{file}: max abs {abs:.3e}, peak {peak:.3}"
        );
    }
}

/// The shipped IDM (f16 file, f32 arithmetic as `plan` runs it) against PyTorch on the run's f32
/// weights (`tests/fixtures/shipped/idm.safetensors`, `make_shipped_fixtures.py --idm`).
#[test]
fn shipped_idm_matches_pytorch_on_its_run_weights() {
    let fx = "shipped/idm.safetensors";
    if !fixture::path(fx).exists() {
        panic!("{fx} is missing: make it with make_shipped_fixtures.py --idm RUN_FILE");
    }
    let io = Fixture::open(fx);
    assert_eq!(io.meta["weights"], IDM_FILE, "{fx}");
    let idm =
        LatentIdm::open(gpu(), shipped(IDM_FILE), DType::F32).unwrap_or_else(|e| panic!("{e}"));
    let (got, _) = idm
        .predict(gpu(), &io.get("input.z_pair"))
        .unwrap_or_else(|e| panic!("{e}"));
    let want = io.get("output.action_norm");
    let (abs, _) = errors(&got, &want);
    let peak = want.data.iter().fold(0.0f32, |m, v| m.max(v.abs()));
    eprintln!("{IDM_FILE}: max abs {abs:.3e} against PyTorch f32 (output peak {peak:.3})");
    // As for the UNets: the f16 weights' rounding, 1 % of the output's peak at most. Measured
    // for the frame IDM of python/runs/idm_frames_rt_5x: 2.2e-3 at peak 9.32 (0.02 %).
    assert!(abs <= 0.01 * peak, "max abs {abs:.3e}, peak {peak:.3}");
}

/// The shipped planner, given the ground-truth active region (the `gt-ar` variant of `eval`,
/// 10 DDIM steps), plans actions nearer the oracle's than the mean action is: the whole
/// pipeline (VAE, planner, IDM) is trained and wired. The same holds for the planner without
/// active regions (`no-ar`) once it ships.
#[test]
fn shipped_planner_plans_towards_the_oracle_on_held_out_scenes() {
    if !shipped(PLANNER_FILE).exists() {
        eprintln!("weights/{PLANNER_FILE} not shipped yet: nothing to check");
        return;
    }
    let task = TEST_SUITE[0];
    let episodes = 2;
    let mut planners = vec![Variant::GtAr];
    if shipped(PLANNER_NO_AR_FILE).exists() {
        planners.push(Variant::NoAr);
    }
    // Strict rules: the thresholds below were measured under them.
    let req = EvalRequest {
        suite: task.name().to_string(),
        rules: Rules::Strict,
        episodes,
        variants: planners
            .iter()
            .copied()
            .chain([Variant::OracleVideo])
            .collect(),
        opts: PlanOptions {
            steps: 10,
            ..PlanOptions::default()
        },
        batch: 1,
        weights: shipped(""),
        strict_weights: true,
        out: None,
        force: false,
        examples: 0,
        defaults: DefaultConfigs::ardup(),
        journals: Vec::new(),
        shard: ardup_gpu::shard::Shard::WHOLE,
    };
    let outcome =
        eval::run(gpu(), &req, &mut |_| {}, &mut |_| {}).unwrap_or_else(|e| panic!("{e}"));
    let row = |v: Variant| {
        outcome
            .rows
            .iter()
            .find(|r| r.variant == v.name() && r.task == task.name())
            .expect("row")
    };
    let ceiling = row(Variant::OracleVideo).task_loss.expect("task loss");

    // The demonstrations' mean action: every clip returns to where it started, so position and
    // yaw average to 0; suction is on for half of the six steps.
    let mean: Action = [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.5];
    let spec = EpisodeSpec {
        task,
        split: Split::Test,
        rules: Rules::Strict,
        first_seed: eval::TEST_SEED,
        episodes,
        shard: ardup_gpu::shard::Shard::WHOLE,
        noise_seed: 0,
        image_size: SIZE,
        give_region: false,
        examples: 0,
        finished: Default::default(),
    };
    let (results, _) = run_episodes(
        &spec,
        &mut common::ConstantPlanner {
            action: mean,
            batch: 1,
        },
        &mut |_| Ok(()),
    )
    .unwrap();
    let floor = Row::new(Variant::GtAr, &task.name(), &results)
        .task_loss
        .expect("task loss");
    // Measured (lavapipe, 2 episodes of Place Bowl, actions executed as pick-place): with the
    // shipped 5x-data IDM gt-ar 0.0346 against 0.1257 for the mean action (0.28), no-ar 0.0427
    // (0.34), the demonstration's own frames 0.0220; with the session-12 IDM 0.0228, 0.0395 and
    // 0.0096. With the frames' own actions and the IDM before those (python/runs/idm): gt-ar
    // 0.0647, no-ar 0.0811, demonstration frames 0.0425.
    for variant in planners {
        let planned = row(variant).task_loss.expect("task loss");
        eprintln!(
            "{} {}: task loss {planned:.4} (success {}) against {floor:.4} for the mean action; \
             oracle video + IDM {ceiling:.4} (success {})",
            variant.name(),
            task.name(),
            row(variant).success_rate,
            row(Variant::OracleVideo).success_rate,
        );
        assert!(
            planned < PLANNER_LIMIT * floor,
            "{}: task loss {planned:.4}, mean action {floor:.4}",
            variant.name()
        );
        // The planner's videos can only lose information against the true ones.
        assert!(
            ceiling < planned,
            "{}: oracle video + IDM {ceiling:.4} should beat planned videos {planned:.4}",
            variant.name()
        );
    }
}
