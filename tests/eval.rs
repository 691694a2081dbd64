//! `ardup-gpu eval` through the library (`eval::run`), on the tiny random-initialised configs
//! so each plan takes well under a second on lavapipe; plus the statistics and the closed loop
//! with injected (oracle) actions, which need no GPU.

mod common;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use ardup_gpu::eval::episodes::{
    region_image, run_episodes, EpisodeResult, EpisodeSpec, OraclePlanner, ScenePlanner, StepPlan,
};
use ardup_gpu::eval::stats::{clustered_rate_ci, task_loss, wilson, Z95};
use ardup_gpu::eval::{self, variant, EvalRequest, Row, Variant};
use ardup_gpu::models::idm::ActionDecoding;
use ardup_gpu::pipeline::batch::SceneInput;
use ardup_gpu::pipeline::cond::cond_channels;
use ardup_gpu::pipeline::{DefaultConfigs, PlanOptions};
use ardup_gpu::sim::env::{Action, Env};
use ardup_gpu::sim::policy::{evaluate, OraclePolicy, Policy};
use ardup_gpu::sim::rules::Rules;
use ardup_gpu::sim::tasks::{Split, TaskId, TEST_SUITE};
use serde_json::Value;

fn scratch(name: &str) -> common::Scratch {
    common::Scratch::dir(&format!("eval-{name}"))
}

/// A weights folder holding only the shipped text encoder.
fn text_only_weights(root: &Path) -> PathBuf {
    let w = root.join("weights");
    if !w.exists() {
        std::fs::create_dir_all(&w).unwrap();
        let text = Path::new(env!("CARGO_MANIFEST_DIR")).join("weights/all-minilm-l6-v2");
        std::os::unix::fs::symlink(text, w.join("all-minilm-l6-v2")).unwrap();
    }
    w
}

fn request(root: &Path, suite: &str, variants: Vec<Variant>) -> EvalRequest {
    EvalRequest {
        suite: suite.into(),
        rules: Rules::Cliport,
        episodes: 2,
        variants,
        opts: PlanOptions {
            steps: 2,
            seed: 3,
            ..PlanOptions::default()
        },
        batch: 2,
        weights: text_only_weights(root),
        strict_weights: false,
        out: None,
        force: false,
        examples: 1,
        defaults: DefaultConfigs::tiny(),
        journals: Vec::new(),
        shard: ardup_gpu::shard::Shard::WHOLE,
    }
}

fn go(req: &EvalRequest) -> ardup_gpu::Result<eval::EvalOutcome> {
    eval::run(common::gpu(), req, &mut |_| {}, &mut |_| {})
}

fn json_lines(rows: &[Row]) -> Vec<Value> {
    rows.iter()
        .map(|r| serde_json::from_str(&serde_json::to_string(r).unwrap()).unwrap())
        .collect()
}

fn close(a: [f64; 2], b: [f64; 2]) -> bool {
    (a[0] - b[0]).abs() < 5e-4 && (a[1] - b[1]).abs() < 5e-4
}

#[test]
fn wilson_matches_known_intervals() {
    // Reference values: the Wilson score formula at z = 1.96 (e.g. 0/10 -> [0, 0.2775]).
    assert!(close(wilson(0, 10, Z95), [0.0, 0.2775]));
    assert!(close(wilson(5, 10, Z95), [0.2366, 0.7634]));
    assert!(close(wilson(10, 10, Z95), [0.7225, 1.0]));
    assert!(close(wilson(1, 10, Z95), [0.0179, 0.4042]));
    assert_eq!(wilson(0, 0, Z95), [0.0, 1.0]);
    // Narrower with more episodes at the same rate.
    let (a, b) = (wilson(5, 10, Z95), wilson(50, 100, Z95));
    assert!(b[1] - b[0] < a[1] - a[0]);
}

#[test]
fn clustered_rate_interval_counts_episodes_not_steps() {
    // Three of ten episodes grasp right on all three steps, seven never: 9 of 30 steps, but
    // the evidence is about ten scenes. The linearised variance gives 9 effective trials
    // (clusters - 1), so the interval is Wilson's for a rate of 0.3 over 9: [0.1021, 0.6175].
    let clustered: Vec<(usize, usize)> = (0..10).map(|k| (if k < 3 { 3 } else { 0 }, 3)).collect();
    let ci = clustered_rate_ci(&clustered, Z95).unwrap();
    assert!(close(ci, [0.1021, 0.6175]), "{ci:?}");
    let plain = wilson(9, 30, Z95);
    assert!(ci[1] - ci[0] > 1.5 * (plain[1] - plain[0]));
    // The same 9 of 30 as thirty one-step episodes: the binomial case, so near the plain
    // Wilson interval over 30 steps (29 effective trials).
    let spread: Vec<(usize, usize)> = (0..30).map(|k| (usize::from(k % 10 < 3), 1)).collect();
    let even = clustered_rate_ci(&spread, Z95).unwrap();
    assert!(
        (even[0] - plain[0]).abs() < 0.01 && (even[1] - plain[1]).abs() < 0.01,
        "{even:?}"
    );
    // Never narrower than the plain interval, and exactly Wilson at a rate of 0.
    assert!(even[1] - even[0] >= plain[1] - plain[0] - 1e-12);
    assert_eq!(
        clustered_rate_ci(&[(0, 4), (0, 2)], Z95),
        Some(wilson(0, 6, Z95))
    );
    assert_eq!(clustered_rate_ci(&[(0, 0), (0, 0)], Z95), None);
}

#[test]
fn chart_axis_fits_the_highest_whisker() {
    use ardup_gpu::eval::chart::{axis_top, bar_chart, RIGHT_PICKS, SUCCESS};
    let result = |seed, success, right_picks| EpisodeResult {
        seed,
        steps: 2,
        reward: 0.0,
        success,
        loss_sum: 0.0,
        loss_steps: 0,
        pick_steps: 2,
        picks: 2,
        right_picks,
        placement_mm: None,
        vs_oracle: None,
    };
    // 1 of 100 successes: Wilson's top is 5.4 %, so a 10 % axis; grasps 100 of 200: 100 %.
    let results: Vec<EpisodeResult> = (0..100).map(|k| result(k, k == 0, 1)).collect();
    let rows = vec![Row::new(Variant::Ardup, "t", &results)];
    assert_eq!(axis_top(&rows, &SUCCESS), 0.1);
    assert_eq!(axis_top(&rows, &RIGHT_PICKS), 1.0);
    // The bar's height follows the axis: 1 % on a 10 % axis is a tenth of the plot, not a stub.
    let chart = bar_chart(&rows, "T", &SUCCESS);
    let bar_rows = (0..chart.height())
        .filter(|&y| (0..chart.width()).any(|x| chart.get_pixel(x, y).0 == [0, 114, 178]))
        .count();
    assert!(bar_rows > 20, "{bar_rows} rows of bar colour");
}

#[test]
fn task_loss_is_mean_abs_difference() {
    let a: Vec<Action> = vec![[0.0; 7]; 6];
    let mut b = a.clone();
    assert_eq!(task_loss(&a, &b), Some(0.0));
    b[2][0] = 0.42;
    b[5][6] = -0.42;
    let l = task_loss(&a, &b).unwrap();
    assert!((l - 0.84 / 42.0).abs() < 1e-7, "{l}");
    assert_eq!(task_loss(&a, &b[..5]), None);
}

/// The same wrong chunk for every scene (a broken planner).
fn still_planner() -> common::ConstantPlanner {
    common::ConstantPlanner {
        action: [0.01, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0],
        batch: 3,
    }
}

fn spec(task: TaskId, episodes: usize) -> EpisodeSpec {
    EpisodeSpec {
        task,
        split: Split::Test,
        rules: Rules::Cliport,
        first_seed: eval::TEST_SEED,
        episodes,
        shard: ardup_gpu::shard::Shard::WHOLE,
        noise_seed: 0,
        image_size: 32,
        give_region: true,
        examples: 0,
        finished: BTreeMap::new(),
    }
}

#[test]
fn injected_oracle_actions_give_zero_task_loss_and_oracle_success() {
    for task in TEST_SUITE {
        let s = spec(task, 5);
        // Batch 2 over 5 episodes: slots are refilled as episodes finish.
        let (results, _) =
            run_episodes(&s, &mut OraclePlanner { batch: 2 }, &mut |_| Ok(())).unwrap();
        let row = Row::new(Variant::Ardup, &task.name(), &results);
        assert_eq!(row.episodes, 5);
        assert_eq!(row.task_loss, Some(0.0), "{}", task.name());
        let mut make = |env: &Env| Box::new(OraclePolicy::new(env)) as Box<dyn Policy>;
        let want = evaluate(
            task,
            Split::Test,
            eval::TEST_SEED,
            5,
            32,
            Rules::Cliport,
            &mut make,
        )
        .unwrap();
        assert_eq!(row.success_rate, want.success_rate, "{}", task.name());
        assert!((row.mean_reward - want.mean_reward).abs() < 1e-6);
        assert!(row.success_rate > 0.5, "the oracle should mostly succeed");
        // The oracle grasps in every step, always an object its goal moves.
        assert_eq!(row.right_pick_rate, Some(1.0), "{}", task.name());
        assert_eq!(row.pick_rate, Some(1.0), "{}", task.name());
        // Its own pick-and-place, read back from its six actions, is where it planned it.
        assert_eq!(row.vs_oracle_steps, row.plans, "{}", task.name());
        for e in results.iter().flat_map(|r| r.vs_oracle.iter().flatten()) {
            assert!(
                e.pick_mm < 1e-3 && e.place_mm < 1e-3 && e.turn_deg < 1e-3,
                "{e:?}"
            );
        }

        let (bad, _) = run_episodes(&s, &mut still_planner(), &mut |_| Ok(())).unwrap();
        let row = Row::new(Variant::Ardup, &task.name(), &bad);
        assert!(row.task_loss.unwrap() > 0.01, "{:?}", row.task_loss);
        assert_eq!(row.success_rate, 0.0);
        // Suction on 0.2 m above the table grasps nothing.
        assert_eq!(row.pick_rate, Some(0.0));
        assert_eq!(row.right_pick_rate, Some(0.0));
        assert!(row.pick_vs_oracle_mm_median.unwrap() > 20.0, "{row:?}");
        // The budget is spent: every episode took its scene's step limit.
        for r in &bad {
            let env = Env::reset(task, Split::Test, r.seed, Rules::Cliport).unwrap();
            assert_eq!(r.steps, env.scene.max_steps, "seed {}", r.seed);
        }
    }
}

#[test]
fn region_image_keeps_masked_pixels_and_whitens_the_rest() {
    let x0 = vec![10, 20, 30, 40, 50, 60];
    assert_eq!(region_image(&x0, &[0, 1]), vec![255, 255, 255, 40, 50, 60]);
}

fn has_fields(v: &Value) {
    for k in ["variant", "task", "episodes", "success_rate", "mean_reward"] {
        assert!(!v[k].is_null(), "missing {k} in {v}");
    }
    let ci = v["ci95"].as_array().expect("ci95 list");
    assert_eq!(ci.len(), 2);
    let (lo, hi) = (ci[0].as_f64().unwrap(), ci[1].as_f64().unwrap());
    let p = v["success_rate"].as_f64().unwrap();
    assert!(
        lo <= p && p <= hi && (0.0..=1.0).contains(&lo) && hi <= 1.0,
        "{v}"
    );
    assert!(
        v["task_loss"].as_f64().unwrap() > 0.0,
        "random planners miss: {v}"
    );
}

#[test]
fn three_variants_run_end_to_end_with_files() {
    let root = scratch("e2e");
    let mut req = request(&root, "test", variant::ALL_VARIANTS.to_vec());
    req.out = Some(root.join("out"));
    let outcome = go(&req).unwrap();
    let lines = json_lines(&outcome.rows);
    // 3 variants x (3 tasks + all).
    assert_eq!(lines.len(), 12);
    for v in &lines {
        has_fields(v);
    }
    for var in ["ardup", "no-ar", "gt-ar"] {
        let all = lines
            .iter()
            .find(|l| l["variant"] == var && l["task"] == "all")
            .unwrap();
        assert_eq!(all["episodes"], 6);
    }
    let out = root.join("out");
    for f in ["success.png", "grasps.png", "results.jsonl", "report.json"] {
        assert!(out.join(f).is_file(), "{f}");
    }
    for f in ["success.png", "grasps.png"] {
        let chart = image::open(out.join(f)).unwrap().to_rgb8();
        assert!(
            chart.pixels().any(|p| p.0 == [0, 114, 178]),
            "{f}: bars drawn"
        );
    }
    let gifs = std::fs::read_dir(out.join("examples")).unwrap().count();
    assert_eq!(gifs, 9, "one example per variant and task");
    let report: Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("report.json")).unwrap()).unwrap();
    assert_eq!(report["weights"]["planner_no_ar"], "random-init");
    for e in std::fs::read_dir(&root).unwrap() {
        let name = e.unwrap().file_name().to_string_lossy().to_string();
        assert!(!name.contains(".tmp-"), "temp folder {name} left behind");
    }
}

#[test]
fn same_seed_gives_identical_json() {
    let root = scratch("det");
    let req = request(
        &root,
        "put-block-in-bowl-seen-colors",
        vec![Variant::Ardup, Variant::GtAr],
    );
    let a = json_lines(&go(&req).unwrap().rows);
    let b = json_lines(&go(&req).unwrap().rows);
    assert_eq!(a, b);
    let mut other = req.clone();
    other.opts.seed = 4;
    let c = json_lines(&go(&other).unwrap().rows);
    assert_ne!(a, c, "another seed should change the task loss");
}

#[test]
fn bad_input_is_a_clear_error() {
    let root = scratch("bad");
    let e = variant::parse_list(&["ardup,bogus".into()]).unwrap_err();
    assert!(e.to_string().contains("unknown variant \"bogus\""), "{e}");
    assert_eq!(
        variant::parse_list(&["gt-ar".into(), "ardup,gt-ar".into()]).unwrap(),
        vec![Variant::GtAr, Variant::Ardup]
    );
    assert_eq!(variant::parse_list(&[]).unwrap().len(), 3);

    let mut req = request(&root, "test", vec![Variant::Ardup]);
    req.episodes = 0;
    let e = go(&req).unwrap_err();
    assert!(
        e.to_string().contains("--episodes must be at least 1"),
        "{e}"
    );

    let mut req = request(&root, "no-such-suite", vec![Variant::Ardup]);
    let e = go(&req).unwrap_err();
    assert!(e.to_string().contains("unknown suite or task"), "{e}");
    req.suite = "test".into();

    // An explicit folder with every file but the no-AR planner's.
    let w = root.join("weights");
    for f in ["vae", "active_region", "planner", "idm"] {
        std::fs::write(w.join(format!("{f}.safetensors")), b"not used").unwrap();
    }
    let mut strict = request(&root, "test", variant::ALL_VARIANTS.to_vec());
    strict.weights = w.clone();
    strict.strict_weights = true;
    let e = go(&strict).unwrap_err().to_string();
    assert!(
        e.contains("planner_no_ar.safetensors (needed by no-ar)"),
        "{e}"
    );
    assert!(!e.contains("vae.safetensors"), "{e}");

    let out = root.join("busy");
    std::fs::create_dir_all(&out).unwrap();
    std::fs::write(out.join("keep.txt"), b"x").unwrap();
    let mut busy = request(&root, "test", vec![Variant::Ardup]);
    busy.out = Some(out.clone());
    let e = go(&busy).unwrap_err().to_string();
    assert!(e.contains("not empty") && e.contains("--force"), "{e}");
    assert!(out.join("keep.txt").exists());
}

#[test]
fn cond_lists_are_checked_against_the_weights() {
    let d = DefaultConfigs::tiny();
    assert_eq!(cond_channels(&d.planner, "p").unwrap().len(), 2);
    assert_eq!(cond_channels(&d.planner_no_ar, "p").unwrap().len(), 1);
    assert_eq!(d.planner_no_ar.in_channels, 8);
    let mut bad = d.planner.clone();
    bad.in_channels = 8;
    let e = cond_channels(&bad, "w/planner.safetensors")
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("w/planner.safetensors") && e.contains("`in_channels` is 8") && e.contains("12"),
        "{e}"
    );
    bad.cond = vec!["x_t".into(), "depth".into()];
    let e = cond_channels(&bad, "p").unwrap_err().to_string();
    assert!(e.contains("unknown condition \"depth\""), "{e}");
}

fn sim_scene(task: TaskId, seed: u64, size: usize, noise: u64) -> SceneInput {
    let env = Env::reset(task, Split::Test, seed, Rules::Cliport).unwrap();
    let frame = env.observe(size);
    SceneInput {
        x0: frame.image.data.clone(),
        instruction: env.instruction().to_string(),
        region: Some(region_image(&frame.image.data, &vec![1; frame.ids.len()])),
        seed: noise,
        start_pose: env.world.effector.pose(),
    }
}

/// The determinism claim rests on this: a scene's plan does not depend on its place in the
/// batch or on its neighbours.
#[test]
fn a_scenes_plan_is_independent_of_its_batch_neighbours() {
    use ardup_gpu::pipeline::batch::{BatchPlanner, RegionSource};
    use ardup_gpu::pipeline::models;
    let root = scratch("rows");
    let defaults = DefaultConfigs::tiny();
    let (m, _) = models::load(common::gpu(), &text_only_weights(&root), &defaults).unwrap();
    let opts = PlanOptions {
        steps: 2,
        guidance: 1.0,
        ..PlanOptions::default()
    };
    let s = m.image_size;
    let scenes: Vec<SceneInput> = TEST_SUITE
        .iter()
        .enumerate()
        .map(|(i, &t)| sim_scene(t, 10 + i as u64, s, 100 + i as u64))
        .collect();
    for source in [RegionSource::Predict, RegionSource::Given] {
        let mut bp =
            BatchPlanner::new(common::gpu(), &m, &m.planner, "planner", source, &opts, 3).unwrap();
        let abc = bp.plan(&scenes).unwrap();
        let rotated = [scenes[2].clone(), scenes[0].clone()];
        let ca = bp.plan(&rotated).unwrap();
        assert_eq!(abc[2].actions, ca[0].actions, "{source:?}: moved to row 0");
        assert_eq!(abc[0].actions, ca[1].actions, "{source:?}: moved to row 1");
        assert_eq!(abc[2].latents.data, ca[0].latents.data);
        assert_ne!(abc[0].actions, abc[1].actions, "scenes differ");
    }
}

/// `ardup-gpu plan` is the evaluation's planner at batch K with one noise source: for the same
/// scene, instruction and seed, `pipeline::plan`'s sample 0 is bit for bit the plan the eval's
/// planner at the same batch size makes of it (at K = 2 beside another scene, in row 1), and
/// sample 1 draws other noise. (Across batch sizes kernels may take other code paths, so
/// bit-identity is promised at one batch size only.)
#[test]
fn plan_and_the_eval_planner_make_bit_identical_plans() {
    use ardup_gpu::eval::episodes::plan_seed;
    use ardup_gpu::pipeline::batch::BatchPlanner;
    use ardup_gpu::pipeline::{image_to_tensor, models, plan};
    let g = common::gpu();
    let root = scratch("one-driver");
    let (m, _) = models::load(g, &text_only_weights(&root), &DefaultConfigs::tiny()).unwrap();
    let s = m.image_size;
    let noise_seed = 7;
    let scene_seed = eval::TEST_SEED + 4;
    // The seed the evaluation gives the first plan of this episode.
    let seed = plan_seed(noise_seed, scene_seed, 0);
    let scene = sim_scene(TEST_SUITE[1], scene_seed, s, seed);
    let neighbour = sim_scene(TEST_SUITE[0], scene_seed + 1, s, seed + 1);
    let x0 = image_to_tensor(s, s, &scene.x0).unwrap();
    let bits = |d: &[f32]| d.iter().map(|v| v.to_bits()).collect::<Vec<_>>();
    let sample = |t: &ardup_gpu::tensor::HostTensor, k: usize| {
        let per = t.numel() / t.shape[0];
        bits(&t.data[k * per..(k + 1) * per])
    };
    for samples in [1, 2] {
        let ctx = format!("K = {samples}");
        let eval_opts = PlanOptions {
            steps: 2,
            guidance: 1.0,
            seed: noise_seed,
            samples: 1,
            decode: false,
            ..PlanOptions::default()
        };
        let mut bp = BatchPlanner::new(
            g,
            &m,
            &m.planner,
            "planner weights",
            Variant::Ardup.region_source(),
            &eval_opts,
            samples,
        )
        .unwrap();
        let mut scenes = vec![neighbour.clone(); samples - 1];
        scenes.push(scene.clone());
        let want = bp.plan(&scenes).unwrap().pop().unwrap();
        let want_region = want.active_region.as_ref().expect("psi's region");

        let opts = PlanOptions {
            steps: 2,
            guidance: 1.0,
            samples,
            seed,
            start_pose: scene.start_pose,
            ..PlanOptions::default()
        };
        let got = plan(g, &m, &x0, &scene.instruction, &opts, &mut |_, _| {}).unwrap();
        assert_eq!(bits(&got.z0.data), bits(&want.z0.data), "{ctx}: z0");
        assert_eq!(
            sample(&got.active_region, 0),
            bits(&want_region.data),
            "{ctx}: region latent"
        );
        assert_eq!(
            sample(&got.latents, 0),
            bits(&want.latents.data),
            "{ctx}: latents"
        );
        let got_actions: Vec<f32> = got.action_rows(0).into_iter().flatten().collect();
        let want_actions: Vec<f32> = want.actions.iter().flatten().copied().collect();
        assert_eq!(bits(&got_actions), bits(&want_actions), "{ctx}: actions");
        if samples == 2 {
            assert_ne!(sample(&got.active_region, 0), sample(&got.active_region, 1));
            assert_ne!(sample(&got.latents, 0), sample(&got.latents, 1));
        }
    }
}

/// A plan's six actions as a [6, 7] tensor, to compare with the IDM's.
fn six_actions(actions: &[Action]) -> ardup_gpu::tensor::HostTensor {
    let flat = actions.iter().flatten().copied().collect();
    ardup_gpu::tensor::HostTensor::new([6, 7], flat).unwrap()
}

/// The text-only weights folder of `scratch(name)` with the frame-IDM fixture as its IDM (and
/// the scratch guard that keeps the folder alive).
fn frame_idm_weights(name: &str) -> (common::Scratch, PathBuf) {
    let root = scratch(name);
    let w = text_only_weights(&root);
    let fixture = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/idm_frames");
    std::fs::copy(
        fixture.join("weights.safetensors"),
        w.join("idm.safetensors"),
    )
    .unwrap();
    (root, w)
}

/// An IDM that reads frames (config `input` "frames") sees x0 as observed and each future
/// latent as the VAE decodes it, rounded to 8-bit levels, in every planner: oracle-video's
/// actions are the IDM's on exactly that clip, and the batch planner plans with it too.
#[test]
fn a_frame_idm_reads_x0_and_the_decoded_future_frames() {
    use ardup_gpu::eval::demo_video::DemoVideoPlanner;
    use ardup_gpu::models::idm::IdmInput;
    use ardup_gpu::pipeline::batch::{round_to_image_levels, BatchPlanner, RegionSource};
    use ardup_gpu::pipeline::{image_to_tensor, models};
    use ardup_gpu::sim::dataset::demonstrate;
    use ardup_gpu::tensor::HostTensor;

    let g = common::gpu();
    let (_root, w) = frame_idm_weights("frame-idm");
    let (models, _) = models::load(g, &w, &DefaultConfigs::tiny()).unwrap();
    assert_eq!(models.idm.config.input, IdmInput::Frames);
    let s = models.image_size;
    assert_eq!(s, 16, "the frame IDM's input size is the image size");
    let task = TEST_SUITE[0];
    let seed = eval::TEST_SEED + 1;
    let (demo, _) = demonstrate(task, Split::Test, seed, s, Rules::Cliport).unwrap();
    let env = Env::reset(task, Split::Test, seed, Rules::Cliport).unwrap();
    let mut planner = DemoVideoPlanner::new(g, &models, 2, ActionDecoding::Frames).unwrap();
    let plans = planner
        .plan_scenes(&[sim_scene(task, seed, s, 0)], &[&env])
        .unwrap();

    let mut clip = image_to_tensor(s, s, &demo[0].frame(0).data).unwrap().data;
    for k in 1..7 {
        let x = image_to_tensor(s, s, &demo[0].frame(k).data).unwrap();
        let z = models.vae.encode(g, &x).unwrap();
        let mut frame = models.vae.decode(g, &z).unwrap();
        round_to_image_levels(&mut frame.data);
        clip.extend(frame.data);
    }
    let clip = HostTensor::new([7, 3, s, s], clip).unwrap();
    let want = models
        .idm
        .plan_actions(g, &clip, &env.world.effector.pose())
        .unwrap();
    let got = six_actions(&plans[0].actions);
    common::assert_close(&got, &want, 1e-4, 1e-3, "frame-IDM oracle-video actions");

    let opts = PlanOptions {
        steps: 2,
        ..PlanOptions::default()
    };
    let mut bp = BatchPlanner::new(
        g,
        &models,
        &models.planner,
        "planner",
        RegionSource::Given,
        &opts,
        2,
    )
    .unwrap();
    let plan = bp.plan(&[sim_scene(task, seed, s, 5)]).unwrap();
    assert_eq!(plan[0].actions.len(), 6);
    assert!(plan[0].actions.iter().flatten().all(|v| v.is_finite()));
}

/// The oracle, recording the scene seed of every state it is asked to plan.
struct SeenPlanner {
    oracle: OraclePlanner,
    seen: Vec<u64>,
}

impl ScenePlanner for SeenPlanner {
    fn batch(&self) -> usize {
        self.oracle.batch
    }
    fn plan_scenes(
        &mut self,
        scenes: &[SceneInput],
        states: &[&Env],
    ) -> ardup_gpu::Result<Vec<StepPlan>> {
        self.seen.extend(states.iter().map(|e| e.seed));
        self.oracle.plan_scenes(scenes, states)
    }
}

#[test]
fn finished_episodes_are_taken_as_they_are_and_not_replayed() {
    let task = TEST_SUITE[0];
    let first = eval::TEST_SEED;
    // Marked results no real episode could give, so taking them is visible.
    let fake = |seed: u64| EpisodeResult {
        seed,
        steps: 99,
        reward: 0.25,
        success: false,
        loss_sum: 7.0,
        loss_steps: 1,
        pick_steps: 3,
        picks: 2,
        right_picks: 1,
        placement_mm: None,
        vs_oracle: None,
    };
    let mut s = spec(task, 5);
    s.finished = [first, first + 2, first + 4]
        .into_iter()
        .map(|seed| (seed, fake(seed)))
        .collect();
    let mut planner = SeenPlanner {
        oracle: OraclePlanner { batch: 2 },
        seen: Vec::new(),
    };
    let mut played = Vec::new();
    let (results, _) = run_episodes(&s, &mut planner, &mut |r| {
        played.push(r.seed);
        Ok(())
    })
    .unwrap();
    assert_eq!(
        results.iter().map(|r| r.seed).collect::<Vec<_>>(),
        (first..first + 5).collect::<Vec<_>>(),
        "results in seed order"
    );
    for k in [0, 2, 4] {
        assert_eq!(results[k], fake(first + k as u64));
    }
    played.sort_unstable();
    assert_eq!(
        played,
        vec![first + 1, first + 3],
        "only the others are played"
    );
    assert!(planner
        .seen
        .iter()
        .all(|&seed| seed == first + 1 || seed == first + 3));

    // An example episode is played again even when finished: its plan is wanted.
    s.examples = 1;
    let (results, _) = run_episodes(&s, &mut OraclePlanner { batch: 2 }, &mut |_| Ok(())).unwrap();
    assert_ne!(results[0], fake(first), "example episode replayed");
    assert_eq!(results[2], fake(first + 2));

    // An error from the callback (a journal that cannot be written) stops the run.
    let err = run_episodes(&spec(task, 2), &mut OraclePlanner { batch: 1 }, &mut |_| {
        Err(ardup_gpu::Error::Invalid("disk full".into()))
    })
    .unwrap_err();
    assert!(err.to_string().contains("disk full"), "{err}");
}

#[test]
fn an_interrupted_eval_resumes_from_its_journal_to_the_same_table() {
    let root = scratch("journal");
    let journal = root.join("episodes.jsonl");
    let mut req = request(&root, "put-block-in-bowl-seen-colors", vec![Variant::Ardup]);
    req.episodes = 3;
    let whole = json_lines(&go(&req).unwrap().rows);

    // A first run stopped after 2 of 3 episodes, then the full command again.
    req.journals = vec![journal.clone()];
    req.episodes = 2;
    go(&req).unwrap();
    let text = std::fs::read_to_string(&journal).unwrap();
    assert_eq!(text.lines().count(), 2, "one line per finished episode");
    // A kill can cut the last line short; it is dropped, not an error.
    std::fs::write(&journal, text.clone() + "{\"variant\": \"ard").unwrap();
    req.episodes = 3;
    let resumed = go(&req).unwrap();
    assert_eq!(
        json_lines(&resumed.rows),
        whole,
        "resumed table = uninterrupted table"
    );
    assert_eq!(resumed.timing[0].resumed, 2);
    let text = std::fs::read_to_string(&journal).unwrap();
    assert_eq!(
        text.lines().count(),
        3,
        "cut line removed, third episode added: {text}"
    );

    // Everything is in the journal now: nothing is played.
    let again = go(&req).unwrap();
    assert_eq!(json_lines(&again.rows), whole);
    assert_eq!((again.timing[0].resumed, again.timing[0].plans), (3, 0));

    // With --out, the example episode is replayed for its GIF but not journalled twice.
    let mut with_gif = req.clone();
    with_gif.out = Some(root.join("out"));
    with_gif.examples = 1;
    let replayed = go(&with_gif).unwrap();
    assert_eq!(json_lines(&replayed.rows), whole);
    assert_eq!(replayed.timing[0].resumed, 2);
    assert_eq!(
        std::fs::read_to_string(&journal).unwrap().lines().count(),
        3,
        "the replayed example is not appended again"
    );

    // Other settings must not mix into the same table.
    let mut other = req.clone();
    other.opts.steps = 3;
    let e = go(&other).unwrap_err().to_string();
    assert!(
        e.contains("episodes.jsonl") && e.contains("steps 2 in the journal, 3 now"),
        "{e}"
    );
    // Nor other rules: the line names both.
    let mut strict = req.clone();
    strict.rules = Rules::Strict;
    let e = go(&strict).unwrap_err().to_string();
    assert!(
        e.contains("rules cliport in the journal, strict now"),
        "{e}"
    );
    // Lines from before rules were recorded were scored by the strict rules.
    let legacy: Vec<String> = std::fs::read_to_string(&journal)
        .unwrap()
        .lines()
        .map(|l| l.replace("\"rules\":\"cliport\",", ""))
        .collect();
    assert!(!legacy[0].contains("rules"), "{}", legacy[0]);
    let legacy_journal = root.join("legacy.jsonl");
    std::fs::write(&legacy_journal, legacy.join("\n") + "\n").unwrap();
    let mut on_legacy = req.clone();
    on_legacy.journals = vec![legacy_journal];
    let e = go(&on_legacy).unwrap_err().to_string();
    assert!(
        e.contains("rules strict in the journal, cliport now"),
        "{e}"
    );
    // Nor another action decoding; lines from before it was recorded executed the frames'.
    let mut frames = req.clone();
    frames.opts.actions = ActionDecoding::Frames;
    let e = go(&frames).unwrap_err().to_string();
    assert!(
        e.contains("actions pick-place in the journal, frames now"),
        "{e}"
    );
    let undecoded: Vec<String> = std::fs::read_to_string(&journal)
        .unwrap()
        .lines()
        .map(|l| l.replace("\"actions\":\"pick-place\",", ""))
        .collect();
    assert!(!undecoded[0].contains("actions"), "{}", undecoded[0]);
    let undecoded_journal = root.join("undecoded.jsonl");
    std::fs::write(&undecoded_journal, undecoded.join("\n") + "\n").unwrap();
    let mut on_undecoded = req.clone();
    on_undecoded.journals = vec![undecoded_journal];
    let e = go(&on_undecoded).unwrap_err().to_string();
    assert!(
        e.contains("actions frames in the journal, pick-place now"),
        "{e}"
    );

    // A damaged line in the middle is an error naming the line.
    let mut lines: Vec<String> = std::fs::read_to_string(&journal)
        .unwrap()
        .lines()
        .map(String::from)
        .collect();
    lines[0] = "not json".into();
    std::fs::write(&journal, lines.join("\n") + "\n").unwrap();
    let e = go(&req).unwrap_err().to_string();
    assert!(e.contains("line 1"), "{e}");
}

/// `oracle-video` plans from the demonstration's own frames: its latents are the VAE's
/// encoding of the frames `sim collect` would record from the same state, and its actions are
/// the IDM's on them (tiny random models: only the wiring is checked here; the shipped weights'
/// ceiling is in shipped_weights.rs).
#[test]
fn oracle_video_decodes_the_demonstrations_own_frames() {
    use ardup_gpu::eval::demo_video::DemoVideoPlanner;
    use ardup_gpu::pipeline::{image_to_tensor, models};
    use ardup_gpu::sim::dataset::demonstrate;
    use ardup_gpu::sim::primitive::PickPlace;
    use ardup_gpu::tensor::HostTensor;

    let g = common::gpu();
    let root = scratch("oracle-video");
    let (models, _) = models::load(g, &text_only_weights(&root), &DefaultConfigs::tiny()).unwrap();
    let s = models.image_size;
    let task = TEST_SUITE[1];
    let seed = eval::TEST_SEED + 3;
    let (demo, _) = demonstrate(task, Split::Test, seed, s, Rules::Cliport).unwrap();
    let env = Env::reset(task, Split::Test, seed, Rules::Cliport).unwrap();
    let scene = sim_scene(task, seed, s, 0);
    // Batch 2 with one scene: the padding row must not leak into the plan.
    let mut planner = DemoVideoPlanner::new(g, &models, 2, ActionDecoding::Frames).unwrap();
    let plans = planner.plan_scenes(&[scene], &[&env]).unwrap();
    assert_eq!(plans.len(), 1);
    let plan = plans[0].plan.as_ref().expect("latents kept");

    let mut latents = Vec::new();
    for k in 0..7 {
        let img = demo[0].frame(k);
        let x = image_to_tensor(s, s, &img.data).unwrap();
        latents.extend(models.vae.encode(g, &x).unwrap().data);
    }
    let [l, h, w] = [plan.z0.shape[1], plan.z0.shape[2], plan.z0.shape[3]];
    let clip = HostTensor::new([7, l, h, w], latents).unwrap();
    let want_z = HostTensor::new([6, l, h, w], clip.data[l * h * w..].to_vec()).unwrap();
    common::assert_close(&plan.latents, &want_z, 1e-4, 1e-3, "demo latents");
    let want = models
        .idm
        .plan_actions(g, &clip, &env.world.effector.pose())
        .unwrap();
    let got = six_actions(&plans[0].actions);
    common::assert_close(&got, &want, 1e-4, 1e-3, "oracle-video actions");
    // The primitive decoding executes the pick and place read from those same actions.
    let start = env.world.effector.pose();
    let rows: [[f32; 7]; 6] = plans[0].actions.clone().try_into().unwrap();
    let primitive = PickPlace::from_actions(&start, &rows).actions(&start);
    let mut planner = DemoVideoPlanner::new(g, &models, 2, ActionDecoding::PickPlace).unwrap();
    let plans = planner
        .plan_scenes(&[sim_scene(task, seed, s, 0)], &[&env])
        .unwrap();
    let got = six_actions(&plans[0].actions);
    let want = six_actions(&primitive);
    common::assert_close(&got, &want, 1e-5, 1e-4, "oracle-video pick-place actions");
    // The match keeps the place, moves the pick at most the snap radius, and executes the
    // primitive.
    let mut matching =
        DemoVideoPlanner::new(g, &models, 2, ActionDecoding::PickPlaceMatch).unwrap();
    let matched = matching
        .plan_scenes(&[sim_scene(task, seed, s, 0)], &[&env])
        .unwrap();
    let rows_m: [[f32; 7]; 6] = matched[0].actions.clone().try_into().unwrap();
    let (read, with_turn) = (
        PickPlace::from_actions(&start, &rows),
        PickPlace::from_actions(&start, &rows_m),
    );
    for (a, b) in read.place.iter().zip(&with_turn.place) {
        assert!(
            (a - b).abs() < 1e-5,
            "place moved: {read:?} -> {with_turn:?}"
        );
    }
    let snap = ardup_gpu::ops::pick_snap::PickSnap::for_size(s).radius * 0.5 / s as f32;
    let moved = (read.pick[0] - with_turn.pick[0]).hypot(read.pick[1] - with_turn.pick[1]);
    assert!(
        moved <= snap + 1e-4,
        "pick moved {moved} m: {read:?} -> {with_turn:?}"
    );
    assert!((read.pick[2] - with_turn.pick[2]).abs() < 1e-5);
    assert!(
        with_turn.turn.abs() <= std::f32::consts::PI + 1e-5,
        "{with_turn:?}"
    );
    let again: Vec<f32> = with_turn.actions(&start).into_iter().flatten().collect();
    common::assert_close(
        &six_actions(&rows_m),
        &HostTensor::new([6, 7], again).unwrap(),
        1e-5,
        1e-4,
        "matched actions are the primitive's",
    );
    // A step that changed nothing shows the same video again: the same plan, bit for bit,
    // without encoding it a second time.
    let encoded = planner.stage_ms["encode"];
    let again = planner
        .plan_scenes(&[sim_scene(task, seed, s, 0)], &[&env])
        .unwrap();
    assert_eq!(again[0].actions, plans[0].actions);
    assert_eq!(
        planner.stage_ms["encode"], encoded,
        "the repeated video was encoded again"
    );
    assert_eq!(
        variant::parse_list(&["oracle-video".into()]).unwrap(),
        vec![Variant::OracleVideo]
    );
}

/// oracle-video samples nothing, so DDIM steps, guidance and the noise seed are not part of
/// its journal settings: its episodes join a journal of any sampler settings, while the
/// planners' episodes keep them.
#[test]
fn oracle_video_journal_lines_do_not_depend_on_sampler_settings() {
    let root = scratch("journal-oracle-video");
    let journal = root.join("episodes.jsonl");
    let mut req = request(
        &root,
        "put-block-in-bowl-seen-colors",
        vec![Variant::OracleVideo],
    );
    req.episodes = 1;
    req.journals = vec![journal.clone()];
    go(&req).unwrap();
    let line: Value =
        serde_json::from_str(std::fs::read_to_string(&journal).unwrap().trim()).unwrap();
    assert!(line["settings"].get("steps").is_none(), "{line}");
    // Batch 2 over one episode is capped at 1 (the_batch_is_capped_at_the_episodes).
    assert_eq!(line["settings"]["batch"], 1, "{line}");

    let mut other = req.clone();
    other.opts.steps = 7;
    other.opts.seed = 11;
    let resumed = go(&other).unwrap();
    assert_eq!((resumed.timing[0].resumed, resumed.timing[0].plans), (1, 0));
}

/// Two evals on one journal would both play every episode and append duplicates: the second
/// is refused while the first holds the file, and may open it once the first is done.
#[test]
fn a_journal_has_one_writer_at_a_time() {
    use ardup_gpu::eval::journal::Journal;
    let root = scratch("journal-lock");
    let path = root.join("episodes.jsonl");
    let first = Journal::open(&path, BTreeMap::new()).unwrap();
    let e = Journal::open(&path, BTreeMap::new())
        .err()
        .expect("second writer refused");
    let e = e.to_string();
    assert!(
        e.contains("episodes.jsonl") && e.contains("another eval is writing this journal"),
        "{e}"
    );
    drop(first);
    Journal::open(&path, BTreeMap::new()).unwrap();
}

/// A run that does not use psi is not refused in psi's name.
#[test]
fn sampler_errors_name_the_sampler_the_variant_uses() {
    let root = scratch("no-ar-steps");
    let mut req = request(&root, "put-block-in-bowl-seen-colors", vec![Variant::NoAr]);
    req.opts.steps = 50;
    let e = go(&req).unwrap_err().to_string();
    assert!(
        e.contains("no-AR planner sampler") && !e.contains("active-region"),
        "{e}"
    );
}

/// Two shards, each with its own journal, then one run over both journals: it plays nothing
/// and prints the table of one unsharded run. Journals whose common episodes disagree are
/// refused naming both.
#[test]
fn sharded_journals_together_give_the_unsharded_table() {
    use ardup_gpu::shard::Shard;
    let root = scratch("shards");
    let mut req = request(&root, "put-block-in-bowl-seen-colors", vec![Variant::Ardup]);
    req.episodes = 3;
    let whole = json_lines(&go(&req).unwrap().rows);
    let (a, b) = (root.join("a.jsonl"), root.join("b.jsonl"));
    for (index, journal, owned) in [(1, &a, 2), (2, &b, 1)] {
        let mut part = req.clone();
        part.shard = Shard { index, count: 2 };
        part.journals = vec![journal.clone()];
        let out = go(&part).unwrap();
        assert_eq!(out.rows[0].episodes, owned, "shard {index}/2");
        let lines = std::fs::read_to_string(journal).unwrap().lines().count();
        assert_eq!(lines, owned);
    }
    let mut merged = req.clone();
    merged.journals = vec![a.clone(), b.clone()];
    let all = go(&merged).unwrap();
    assert_eq!(
        json_lines(&all.rows),
        whole,
        "merged shards = one unsharded run"
    );
    assert_eq!((all.timing[0].resumed, all.timing[0].plans), (3, 0));

    // Shard 2's journal also holds an episode of shard 1, with another result.
    let first = std::fs::read_to_string(&a)
        .unwrap()
        .lines()
        .next()
        .unwrap()
        .to_string();
    let changed = first.replacen("\"loss_sum\":", "\"loss_sum\":9", 1);
    assert_ne!(changed, first);
    let text = std::fs::read_to_string(&b).unwrap() + &changed + "\n";
    std::fs::write(&b, text).unwrap();
    let e = go(&merged).unwrap_err().to_string();
    assert!(
        e.contains("b.jsonl") && e.contains("a.jsonl") && e.contains("overlapped"),
        "{e}"
    );
}

/// A batch wider than the episodes is capped at them (it would plan padding), and the journal
/// records the batch used.
#[test]
fn the_batch_is_capped_at_the_episodes() {
    let root = scratch("batch-cap");
    let journal = root.join("j.jsonl");
    let mut req = request(
        &root,
        "put-block-in-bowl-seen-colors",
        vec![Variant::OracleVideo],
    );
    req.episodes = 1;
    req.batch = 200;
    req.journals = vec![journal.clone()];
    go(&req).unwrap();
    let line: Value =
        serde_json::from_str(std::fs::read_to_string(&journal).unwrap().trim()).unwrap();
    assert_eq!(line["settings"]["batch"], 1);
}

/// UNets trained with token conditioning (`text_ctx_dim`) read the instruction's token states
/// in both planners, padded to the engine's slots; an instruction longer than the slots is an
/// error naming the limit for them, and no matter for UNets that read the sentence vector only.
#[test]
fn token_conditioned_unets_read_the_instruction_in_both_planners() {
    use ardup_gpu::pipeline::batch::{BatchPlanner, RegionSource};
    use ardup_gpu::pipeline::{models, plan, TEXT_TOKEN_SLOTS};
    let root = scratch("tokens");
    let w = text_only_weights(&root);
    let mut defaults = DefaultConfigs::tiny();
    defaults.active_region.text_ctx_dim = 384;
    defaults.planner.text_ctx_dim = 384;
    let (m, _) = models::load(common::gpu(), &w, &defaults).unwrap();
    let opts = PlanOptions {
        steps: 2,
        guidance: 1.0,
        ..PlanOptions::default()
    };
    let s = m.image_size;
    let scene = sim_scene(TEST_SUITE[0], 3, s, 9);
    let mut other = scene.clone();
    other.instruction = "put the blue blocks in a yellow bowl".into();
    let mut bp = BatchPlanner::new(
        common::gpu(),
        &m,
        &m.planner,
        "planner",
        RegionSource::Predict,
        &opts,
        2,
    )
    .unwrap();
    let both = bp.plan(&[scene.clone(), other.clone()]).unwrap();
    assert!(both
        .iter()
        .all(|p| p.latents.data.iter().all(|v| v.is_finite())));
    assert_ne!(
        both[0].latents.data, both[1].latents.data,
        "the instruction changes the plan"
    );
    let alone = bp.plan(std::slice::from_ref(&other)).unwrap();
    assert_eq!(alone[0].latents.data, both[1].latents.data);
    let x0 = ardup_gpu::pipeline::image_to_tensor(s, s, &scene.x0).unwrap();
    let single = plan(
        common::gpu(),
        &m,
        &x0,
        &scene.instruction,
        &opts,
        &mut |_, _| {},
    )
    .unwrap();
    assert!(single.latents.data.iter().all(|v| v.is_finite()));

    let long = format!(
        "put the {} block in a red bowl",
        "very ".repeat(TEXT_TOKEN_SLOTS)
    );
    let err = plan(common::gpu(), &m, &x0, &long, &opts, &mut |_, _| {})
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("at most 32") && err.contains("active-region weights"),
        "{err}"
    );
    let (pooled, _) = models::load(common::gpu(), &w, &DefaultConfigs::tiny()).unwrap();
    assert!(plan(common::gpu(), &pooled, &x0, &long, &opts, &mut |_, _| {}).is_ok());
}

/// `bench --plan --profile`: every stage of a plan comes back with its ops' GPU times, the
/// samplers' convs among them, and the timed plans are not changed by profiling.
#[test]
fn plan_profile_times_every_stage_by_op() {
    use ardup_gpu::pipeline::bench::time_plans;
    use ardup_gpu::pipeline::models;
    let root = scratch("profile");
    let (m, _) = models::load(
        common::gpu(),
        &text_only_weights(&root),
        &DefaultConfigs::tiny(),
    )
    .unwrap();
    let scene = sim_scene(TEST_SUITE[0], 3, m.image_size, 4);
    let (timing, profiles) = time_plans(common::gpu(), &m, &scene, 2, 1, true).unwrap();
    let stages: Vec<&str> = profiles.iter().map(|(s, _)| *s).collect();
    // The default decoding matches the turn on decoded frames, so the IDM stage decodes the
    // planned latents ("idm decode") even for this latent IDM.
    assert_eq!(
        stages,
        [
            "encode",
            "active_region",
            "planner",
            "idm decode",
            "idm",
            "decode"
        ]
    );
    for (stage, p) in &profiles {
        assert!(!p.rows.is_empty(), "{stage}: no ops");
        assert!(
            p.rows.iter().all(|r| r.total_ns > 0.0 && r.count > 0),
            "{stage}: {p}"
        );
    }
    let planner = &profiles[2].1;
    assert!(
        planner.rows.iter().any(|r| r.op.starts_with("conv2d")),
        "{planner}"
    );
    assert!(timing.total_ms > 0.0 && timing.stage_ms.contains_key("planner"));
    let (_, none) = time_plans(common::gpu(), &m, &scene, 2, 1, false).unwrap();
    assert!(none.is_empty());
}

/// With a frame IDM, a plan's pictures reuse the frames the IDM stage decoded instead of
/// decoding them again; they are what a separate decode of the planned latents gives, bit for
/// bit (the VAE computes an image the same way whatever its batch).
#[test]
fn a_frame_idm_plan_reuses_its_decoded_frames_for_the_pictures() {
    use ardup_gpu::pipeline::batch::{decode_latents, BatchPlanner};
    use ardup_gpu::pipeline::models;
    let g = common::gpu();
    let (_root, w) = frame_idm_weights("frame-idm-reuse");
    let (m, _) = models::load(g, &w, &DefaultConfigs::tiny()).unwrap();
    let opts = PlanOptions {
        steps: 2,
        decode: true,
        ..PlanOptions::default()
    };
    let mut bp = BatchPlanner::for_plan(g, &m, &opts).unwrap();
    let scene = sim_scene(TEST_SUITE[1], 5, m.image_size, 6);
    let x0 = ardup_gpu::pipeline::image_to_tensor(m.image_size, m.image_size, &scene.x0).unwrap();
    let plan = bp
        .plan_samples(&x0, &scene.instruction, 7, scene.start_pose, &mut |_, _| {})
        .unwrap();
    let frames = plan.frames.expect("decode asked for the frames");
    let [k, h, l, zh, zw] = plan.latents.shape[..] else {
        panic!("latents {:?}", plan.latents.shape)
    };
    let flat = plan.latents.clone().reshape([k * h, l, zh, zw]).unwrap();
    let again = decode_latents(g, &m, &flat).unwrap();
    assert_eq!(frames.data, again.data);
}
