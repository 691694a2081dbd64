//! `ardup-gpu plan` through the library entry point (`pipeline::sim::run`), on the tiny
//! random-initialised configs so each plan takes seconds on lavapipe.

mod common;

use std::path::{Path, PathBuf};

use ardup_gpu::models::weights::WeightFile;
use ardup_gpu::pipeline::sim::{run, RunRequest, Scene};
use ardup_gpu::pipeline::{DefaultConfigs, PlanOptions};
use ardup_gpu::sim::rules::Rules;
use serde_json::Value;

fn scratch(name: &str) -> common::Scratch {
    common::Scratch::dir(&format!("plan-{name}"))
}

/// A weights folder with only the shipped text encoder: every other component is random.
fn weights_dir(root: &Path) -> PathBuf {
    let w = root.join("weights");
    std::fs::create_dir_all(&w).unwrap();
    let text = Path::new(env!("CARGO_MANIFEST_DIR")).join("weights/all-minilm-l6-v2");
    std::os::unix::fs::symlink(text, w.join("all-minilm-l6-v2")).unwrap();
    w
}

fn write_png(path: &Path, side: u32, seed: u64) {
    let mut rng = common::Rng::new(seed);
    let img = image::RgbImage::from_fn(side, side, |_, _| {
        image::Rgb([0, 1, 2].map(|_| rng.range(0, 256) as u8))
    });
    img.save(path).unwrap();
}

fn request(root: &Path, scene: Scene, out: &str, opts: PlanOptions) -> RunRequest {
    RunRequest {
        scene,
        rules: Rules::Cliport,
        weights: weights_dir_cached(root),
        opts,
        out: root.join(out),
        force: false,
        defaults: DefaultConfigs::tiny(),
    }
}

fn weights_dir_cached(root: &Path) -> PathBuf {
    let w = root.join("weights");
    if w.exists() {
        w
    } else {
        weights_dir(root)
    }
}

fn image_scene(root: &Path, side: u32) -> Scene {
    let path = root.join(format!("x0_{side}.png"));
    write_png(&path, side, 7);
    Scene::Image {
        path,
        instruction: "put the red block in the green bowl".into(),
    }
}

fn quick(steps: usize) -> PlanOptions {
    PlanOptions {
        steps,
        ..PlanOptions::default()
    }
}

fn go(req: &RunRequest) -> (ardup_gpu::Result<Value>, Vec<String>) {
    let mut logs = Vec::new();
    let r = run(
        common::gpu(),
        req,
        &mut |m: &str| logs.push(m.to_string()),
        &mut |_, _| {},
    );
    (r, logs)
}

fn read_json(p: &Path) -> Value {
    serde_json::from_str(&std::fs::read_to_string(p).unwrap()).unwrap()
}

/// No `.NAME.tmp-*` sibling may survive a run, failed or not.
fn assert_no_temp(root: &Path) {
    for e in std::fs::read_dir(root).unwrap() {
        let name = e.unwrap().file_name().to_string_lossy().to_string();
        assert!(!name.contains(".tmp-"), "left over temp folder {name}");
    }
}

#[test]
fn plan_writes_every_file_with_guidance_and_samples() {
    let root = scratch("files");
    let opts = PlanOptions {
        steps: 2,
        guidance: 1.0,
        samples: 2,
        ..PlanOptions::default()
    };
    let req = request(&root, image_scene(&root, 16), "out", opts);
    let (report, logs) = go(&req);
    let report = report.expect("plan");
    let out = root.join("out");
    for f in [
        "active_region.png",
        "active_region_overlay.png",
        "plan.gif",
        "actions.json",
        "latents.safetensors",
        "report.json",
        "sample_1/active_region.png",
        "sample_1/plan.gif",
        "plan_large.gif",
        "active_region_overlay_large.png",
    ] {
        assert!(out.join(f).is_file(), "missing {f}");
    }
    // The enlarged views: 16 px models' pictures at 16x, sharp 256 px squares.
    let big = image::open(out.join("active_region_overlay_large.png")).unwrap();
    assert_eq!((big.width(), big.height()), (256, 256));
    let small = image::open(out.join("active_region_overlay.png"))
        .unwrap()
        .to_rgb8();
    assert_eq!(big.to_rgb8().get_pixel(255, 37), small.get_pixel(15, 2));
    for i in 1..=6 {
        let f = out.join(format!("frames/{i:02}.png"));
        let img = image::open(&f).unwrap();
        assert_eq!((img.width(), img.height()), (16, 16), "{}", f.display());
    }
    let actions = read_json(&out.join("actions.json"));
    let rows = actions["actions"].as_array().unwrap();
    assert_eq!(rows.len(), 6);
    assert!(rows.iter().all(|r| r.as_array().unwrap().len() == 7));
    assert!(rows
        .iter()
        .flat_map(|r| r.as_array().unwrap())
        .all(|v| v.as_f64().unwrap().is_finite()));
    assert_eq!(actions["samples"].as_array().unwrap().len(), 2);
    assert_eq!(actions["dimensions"].as_array().unwrap().len(), 7);
    assert_eq!(actions["units"].as_array().unwrap().len(), 7);

    let lat = WeightFile::open(out.join("latents.safetensors")).unwrap();
    assert_eq!(lat.shape("x0").unwrap(), [1, 4, 4, 4]);
    assert_eq!(lat.shape("active_region").unwrap(), [2, 4, 4, 4]);
    assert_eq!(lat.shape("plan").unwrap(), [2, 6, 4, 4, 4]);
    // Two samples draw different noise, so their plans differ.
    let plan = lat.tensor("plan").unwrap();
    let half = plan.data.len() / 2;
    assert_ne!(plan.data[..half], plan.data[half..]);

    assert_eq!(report, read_json(&out.join("report.json")));
    assert_eq!(report["weights"]["vae"], "random-init");
    assert_eq!(report["weights"]["planner"], "random-init");
    assert_eq!(report["weights"]["text_encoder"], "file");
    assert!(report["peak_gpu_bytes"].as_u64().unwrap() > 0);
    for s in ["encode", "active_region", "planner", "idm", "decode"] {
        assert!(report["stages"][s]["ms"].as_f64().unwrap() > 0.0, "{s}");
    }
    // The samplers report their host-side cost per step, recorded once for the whole loop.
    for s in ["active_region", "planner"] {
        let st = &report["stages"][s];
        let per_step = st["cpu_ms_per_step"].as_f64().unwrap_or(-1.0);
        let total = st["cpu_total_ms_per_step"].as_f64().unwrap_or(-1.0);
        assert!(per_step > 0.0 && total >= per_step, "{s}: {st}");
        assert!(st["dispatches"].as_u64().unwrap_or(0) > 0, "{s}: {st}");
    }
    assert!(report["stages"]["encode"].get("cpu_ms_per_step").is_none());
    assert_eq!(
        logs.iter()
            .filter(|l| l.contains("RANDOM-INITIALISED"))
            .count(),
        4,
        "{logs:?}"
    );
    assert_no_temp(&root);
}

#[test]
fn same_seed_is_bit_identical_and_no_decode_skips_frames() {
    let root = scratch("determinism");
    let scene = image_scene(&root, 24);
    let opts = PlanOptions {
        decode: false,
        ..quick(2)
    };
    let (r, logs) = go(&request(&root, scene.clone(), "a", opts.clone()));
    r.expect("plan a");
    // A 24x24 input is resized to the models' 16x16 with a notice.
    assert!(logs.iter().any(|l| l.contains("resized")), "{logs:?}");
    go(&request(&root, scene.clone(), "b", opts.clone()))
        .0
        .expect("plan b");
    let other = PlanOptions { seed: 1, ..opts };
    go(&request(&root, scene, "c", other)).0.expect("plan c");
    let bytes = |d: &str, f: &str| std::fs::read(root.join(d).join(f)).unwrap();
    assert_eq!(
        bytes("a", "latents.safetensors"),
        bytes("b", "latents.safetensors")
    );
    assert_eq!(bytes("a", "actions.json"), bytes("b", "actions.json"));
    assert_eq!(
        bytes("a", "active_region.png"),
        bytes("b", "active_region.png")
    );
    assert_ne!(
        bytes("a", "latents.safetensors"),
        bytes("c", "latents.safetensors")
    );
    for d in ["a", "b"] {
        assert!(!root.join(d).join("frames").exists());
        assert!(!root.join(d).join("plan.gif").exists());
        assert!(root.join(d).join("active_region.png").exists());
    }
    // An instruction over the encoder's 256 tokens is cut, and the plan says so.
    let Scene::Image { path, .. } = image_scene(&root, 16) else {
        unreachable!()
    };
    let long = Scene::Image {
        path,
        instruction: "put the red block in the green bowl ".repeat(40),
    };
    let (r, logs) = go(&request(&root, long, "d", quick(2)));
    r.expect("plan d");
    let cut = |l: &str| l.contains("truncated to the encoder's limit of 256");
    assert!(logs.iter().any(|l| cut(l)), "{logs:?}");
    let report: Value =
        serde_json::from_slice(&std::fs::read(root.join("d/report.json")).unwrap()).unwrap();
    assert!(cut(report["warnings"][0].as_str().unwrap()), "{report}");
}

#[test]
fn bad_inputs_are_errors_and_leave_nothing() {
    let root = scratch("bad");
    let err = |req: RunRequest| {
        let (r, _) = go(&req);
        let e = r.expect_err("should fail").to_string();
        assert!(
            !req.out.exists() || req.force,
            "{} was created",
            req.out.display()
        );
        e
    };
    let missing = Scene::Image {
        path: root.join("nope.png"),
        instruction: "x".into(),
    };
    assert!(err(request(&root, missing, "o1", quick(2))).contains("nope.png"));

    let garbage = root.join("garbage.png");
    std::fs::write(&garbage, b"not a png").unwrap();
    let scene = Scene::Image {
        path: garbage,
        instruction: "x".into(),
    };
    assert!(err(request(&root, scene, "o2", quick(2))).contains("cannot read the image"));

    let unknown = Scene::Sim {
        task: Some("juggle-chainsaws".into()),
    };
    assert!(err(request(&root, unknown, "o3", quick(2))).contains("unknown task"));

    let scene = image_scene(&root, 16);
    for steps in [0, 21] {
        let e = err(request(&root, scene.clone(), "o4", quick(steps)));
        assert!(e.contains("steps must be in 1..=20"), "{e}");
    }
    let e = err(request(
        &root,
        scene.clone(),
        "o5",
        PlanOptions {
            samples: 0,
            ..quick(2)
        },
    ));
    assert!(e.contains("samples"), "{e}");

    // An existing non-empty folder is refused and left as it was.
    let full = root.join("full");
    std::fs::create_dir_all(&full).unwrap();
    std::fs::write(full.join("keep.txt"), b"mine").unwrap();
    let (r, _) = go(&request(&root, scene.clone(), "full", quick(2)));
    assert!(r.unwrap_err().to_string().contains("--force"));
    assert_eq!(std::fs::read(full.join("keep.txt")).unwrap(), b"mine");

    // Unwritable: the parent is a file.
    let file = root.join("afile");
    std::fs::write(&file, b"").unwrap();
    let mut req = request(&root, scene, "x", quick(2));
    req.out = file.join("out");
    let (r, _) = go(&req);
    assert!(r.unwrap_err().to_string().contains("cannot create"));
    assert_no_temp(&root);
}

#[test]
fn sim_scene_plans_and_executes() {
    let root = scratch("sim");
    let scene = Scene::Sim {
        task: Some("put-block-in-bowl-seen-colors".into()),
    };
    let mut req = request(&root, scene, "out", quick(1));
    // --force over an existing empty folder is accepted too.
    std::fs::create_dir_all(&req.out).unwrap();
    req.force = true;
    let (r, _) = go(&req);
    let report = r.expect("sim plan");
    let sim = &report["sim"];
    assert_eq!(sim["task"], "put-block-in-bowl-seen-colors");
    let steps = sim["steps"].as_u64().unwrap();
    assert!(steps >= 1 && steps <= sim["max_steps"].as_u64().unwrap());
    assert_eq!(report["plans"].as_u64().unwrap(), steps);
    assert!(sim["reward"].as_f64().unwrap().is_finite());
    assert!(root.join("out/actions.json").is_file());
    assert!(!sim["instructions"][0].as_str().unwrap().is_empty());
    assert_no_temp(&root);
}

/// A weights folder whose files come from different configurations must be refused before any
/// work, naming both files and the field that disagrees.
#[test]
fn weights_whose_configs_disagree_are_refused_naming_both_files() {
    let root = scratch("mismatch");
    let fixtures = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures");
    let components = [
        "vae.safetensors",
        "active_region.safetensors",
        "planner.safetensors",
        "idm.safetensors",
    ];
    let cases = [
        // A psi checkpoint (F=1, 8 input channels) where the planner (F=6, 12 channels) belongs.
        (
            "planner.safetensors",
            "unet_ar",
            ["frames 1", "in_channels 8"],
        ),
        // A planner (3 conditions, F=6) where the active-region model (2 conditions) belongs.
        (
            "active_region.safetensors",
            "unet_video",
            ["frames 6", "in_channels 12"],
        ),
    ];
    for (i, (file, fixture, found)) in cases.into_iter().enumerate() {
        let case = root.join(format!("case{i}"));
        std::fs::create_dir_all(&case).unwrap();
        let w = weights_dir(&case);
        std::fs::copy(
            fixtures.join("vae/weights.safetensors"),
            w.join("vae.safetensors"),
        )
        .unwrap();
        std::fs::copy(
            fixtures.join(fixture).join("weights.safetensors"),
            w.join(file),
        )
        .unwrap();
        let mut req = request(&case, image_scene(&case, 16), "out", quick(2));
        req.weights = w;
        let (r, _) = go(&req);
        let e = r.expect_err("mismatched configs must fail").to_string();
        assert!(e.contains("disagree"), "{e}");
        assert!(e.contains(file), "the odd file named: {e}");
        let others = components.iter().filter(|c| **c != file && e.contains(*c));
        assert!(others.count() >= 1, "the file it disagrees with named: {e}");
        assert!(
            found.iter().any(|f| e.contains(f)),
            "field and found value named: {e}"
        );
        assert!(!req.out.exists(), "nothing written on a config error");
    }
}

/// A run killed before it could commit (kill -9, SIGTERM) leaves its hidden temp folder; the
/// next run into the same target removes it when its process is gone, and leaves a live
/// process's alone.
#[test]
fn stale_temp_folders_of_killed_runs_are_removed() {
    use ardup_gpu::pipeline::output::OutDir;
    let root = scratch("stale-tmp");
    let dead = root.join(".out.tmp-999999999");
    let live = root.join(".out.tmp-1");
    let other = root.join(".other.tmp-999999999");
    for d in [&dead, &live, &other] {
        std::fs::create_dir_all(d.join("frames")).unwrap();
    }
    let out = OutDir::create(&root.join("out"), false).unwrap();
    assert!(!dead.exists(), "the dead run's temporary is removed");
    assert!(live.exists() && other.exists());
    drop(out);
    let left: Vec<String> = std::fs::read_dir(&root)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().to_string())
        .collect();
    assert!(
        !left
            .iter()
            .any(|n| n.contains(&std::process::id().to_string())),
        "{left:?}"
    );
}

fn cli(args: &[&str]) -> std::process::Output {
    std::process::Command::new(env!("CARGO_BIN_EXE_ardup-gpu"))
        .args(args)
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .output()
        .unwrap()
}

fn write_latent_file(path: &Path, tensors: &[(&str, Vec<usize>)]) {
    let data: Vec<(String, Vec<u8>, Vec<usize>)> = tensors
        .iter()
        .map(|(k, s)| {
            let n: usize = s.iter().product();
            let bytes = (0..n)
                .flat_map(|i| ((i % 7) as f32 * 0.1).to_le_bytes())
                .collect();
            (k.to_string(), bytes, s.clone())
        })
        .collect();
    let views: Vec<(String, safetensors::tensor::TensorView)> = data
        .iter()
        .map(|(k, b, s)| {
            let v = safetensors::tensor::TensorView::new(safetensors::Dtype::F32, s.clone(), b);
            (k.clone(), v.unwrap())
        })
        .collect();
    std::fs::write(path, safetensors::serialize(views, None).unwrap()).unwrap();
}

fn actions_of(out: &std::process::Output) -> usize {
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: Value = serde_json::from_slice(&out.stdout).unwrap();
    v["actions"].as_array().unwrap().len()
}

/// The commands read each other's files: `vae encode` of several images writes a clip the IDM
/// reads, and so is a plan's latents.safetensors; wrong channel counts are named as such.
#[test]
fn idm_reads_what_vae_encode_and_plan_write() {
    let root = scratch("file-flow");
    let (a, b) = (root.join("a.png"), root.join("b.png"));
    write_png(&a, 64, 1);
    write_png(&b, 64, 2);
    let enc = root.join("clip.safetensors");
    let (a, b, e) = (
        a.to_str().unwrap(),
        b.to_str().unwrap(),
        enc.to_str().unwrap(),
    );
    let out = cli(&["vae", "encode", a, b, "--out", e]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert_eq!(actions_of(&cli(&["idm", e])), 1, "two frames, one action");

    let plan = root.join("plan_latents.safetensors");
    write_latent_file(
        &plan,
        &[("x0", vec![1, 4, 16, 16]), ("plan", vec![2, 6, 4, 16, 16])],
    );
    let p = plan.to_str().unwrap();
    assert_eq!(actions_of(&cli(&["idm", p, "--sample", "1"])), 6);
    // A plan's seven latents make one pick-and-place; two frames cannot.
    let primitive = cli(&["idm", p, "--actions", "pick-place"]);
    assert_eq!(actions_of(&primitive), 6);
    let v: Value = serde_json::from_slice(&primitive.stdout).unwrap();
    let suction: Vec<f64> = v["actions"]
        .as_array()
        .unwrap()
        .iter()
        .map(|r| r[6].as_f64().unwrap())
        .collect();
    assert_eq!(suction, [0.0, 1.0, 1.0, 1.0, 0.0, 0.0]);
    let err = cli(&["idm", e, "--actions", "pick-place"]);
    let text = String::from_utf8_lossy(&err.stderr);
    assert!(
        !err.status.success() && text.contains("--actions frames"),
        "{text}"
    );
    let err = cli(&["idm", p, "--sample", "2"]);
    assert!(String::from_utf8_lossy(&err.stderr).contains("holds 2 sample(s)"));

    let three = root.join("three.safetensors");
    write_latent_file(&three, &[("latents", vec![3, 3, 16, 16])]);
    let err = cli(&["idm", three.to_str().unwrap()]);
    let text = String::from_utf8_lossy(&err.stderr);
    assert!(
        !err.status.success() && text.contains("have 3 channels where the"),
        "{text}"
    );
}

/// Wrong components and outputs are named before any work: an IDM file given as the text
/// encoder, a folder or an unknown extension as vae decode's image.
#[test]
fn wrong_component_and_output_are_named_first() {
    let out = cli(&[
        "text",
        "embed",
        "hi",
        "--weights",
        "weights/idm.safetensors",
        "--out",
        "x",
    ]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("holds `latent_idm` weights, not a text encoder"),
        "{err}"
    );
    assert!(!err.contains("tokenizer"), "{err}");
    let root = scratch("decode-out");
    let r = root.to_str().unwrap();
    let out = cli(&["vae", "decode", "missing.safetensors", "--out", r]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success() && err.contains("is a folder"),
        "{err}"
    );
    let odd = root.join("a.xyz");
    let out = cli(&[
        "vae",
        "decode",
        "missing.safetensors",
        "--out",
        odd.to_str().unwrap(),
    ]);
    assert!(String::from_utf8_lossy(&out.stderr).contains("names no image format"));
}

/// The diffusers folder: a config with everything `AutoencoderKL` needs and the weights under
/// its key names (opened by diffusers in python/tests/test_diffusers_folder.py).
#[test]
fn vae_exports_a_diffusers_folder() {
    let root = scratch("diffusers");
    let out = root.join("vae");
    let o = cli(&["vae", "export-diffusers", "--out", out.to_str().unwrap()]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let cfg: Value =
        serde_json::from_slice(&std::fs::read(out.join("config.json")).unwrap()).unwrap();
    assert_eq!(cfg["_class_name"], "AutoencoderKL");
    assert_eq!(cfg["act_fn"], "silu");
    let levels = cfg["block_out_channels"].as_array().unwrap().len();
    assert_eq!(cfg["down_block_types"].as_array().unwrap().len(), levels);
    assert_eq!(cfg["up_block_types"][0], "UpDecoderBlock2D");
    let w = WeightFile::open(out.join("diffusion_pytorch_model.safetensors")).unwrap();
    let shipped = WeightFile::open("weights/vae.safetensors").unwrap();
    assert_eq!(w.len(), shipped.len());
    for k in [
        "encoder.conv_in.weight",
        "decoder.mid_block.attentions.0.to_q.weight",
    ] {
        assert_eq!(w.tensor(k).unwrap(), shipped.tensor(k).unwrap(), "{k}");
    }
    let again = cli(&["vae", "export-diffusers", "--out", out.to_str().unwrap()]);
    assert!(String::from_utf8_lossy(&again.stderr).contains("--force"));
}

/// vae decode of a latent with the wrong channel count says so in the file's terms.
#[test]
fn vae_decode_names_a_channel_mismatch() {
    let root = scratch("decode-channels");
    let l3 = root.join("l3.safetensors");
    write_latent_file(&l3, &[("latent", vec![1, 3, 16, 16])]);
    let png = root.join("x.png");
    let o = cli(&[
        "vae",
        "decode",
        l3.to_str().unwrap(),
        "--out",
        png.to_str().unwrap(),
    ]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("the latent has 3 channels where the VAE"),
        "{err}"
    );
    assert!(!png.exists());
}

/// SIGTERM (a scheduler's kill, Ctrl-C's SIGINT alike) during `plan --out` removes the hidden
/// temp folder before the process exits with 130; nothing is left for a later run to clean.
#[test]
fn a_signalled_plan_removes_its_temp_folder() {
    let root = scratch("sigterm");
    let out = root.join("out");
    let child = std::process::Command::new(env!("CARGO_BIN_EXE_ardup-gpu"))
        .args(["plan", "--steps", "2", "--out"])
        .arg(&out)
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let tmp = root.join(format!(".out.tmp-{}", child.id()));
    let (code, stderr) = common::sigterm_when(child, "the plan's temp folder", || tmp.exists());
    assert_eq!(code, Some(130), "{stderr}");
    assert!(stderr.contains("interrupted"), "{stderr}");
    assert!(!tmp.exists() && !out.exists());
    assert_no_temp(&root);
}

/// `idm` with an IDM that reads frames decodes the latents through `--vae` (here the tiny VAE
/// fixture, 4x4 latents to 16 px frames), with `--x0`'s image as the first frame when given.
#[test]
fn idm_decodes_latents_for_an_idm_that_reads_frames() {
    let root = scratch("frame-idm-cli");
    let fx = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures");
    let (idm, vae) = (
        fx.join("idm_frames/weights.safetensors"),
        fx.join("vae/weights.safetensors"),
    );
    let clip = root.join("clip.safetensors");
    write_latent_file(&clip, &[("latents", vec![3, 4, 4, 4])]);
    let (x0a, x0b) = (root.join("a.png"), root.join("b.png"));
    write_png(&x0a, 16, 1);
    write_png(&x0b, 16, 2);
    let run = |extra: &[&str]| {
        let mut args = vec![
            "idm",
            clip.to_str().unwrap(),
            "--weights",
            idm.to_str().unwrap(),
            "--vae",
            vae.to_str().unwrap(),
        ];
        args.extend(extra);
        let out = cli(&args);
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
        let v: Value = serde_json::from_slice(&out.stdout).unwrap();
        v["actions"].as_array().unwrap().clone()
    };
    let decoded = run(&[]);
    assert_eq!(decoded.len(), 2);
    let (a, b) = (
        run(&["--x0", x0a.to_str().unwrap()]),
        run(&["--x0", x0b.to_str().unwrap()]),
    );
    assert_ne!(a[0], b[0], "the first pair reads x0's image");
    assert_ne!(a[0], decoded[0]);
    assert_eq!(run(&["--x0", x0a.to_str().unwrap()]), a, "repeatable");
    write_png(&x0a, 20, 1);
    let err = cli(&[
        "idm",
        clip.to_str().unwrap(),
        "--weights",
        idm.to_str().unwrap(),
        "--vae",
        vae.to_str().unwrap(),
        "--x0",
        x0a.to_str().unwrap(),
    ]);
    let text = String::from_utf8_lossy(&err.stderr);
    assert!(
        !err.status.success() && text.contains("x0 is 20x20, the decoded frames 16x16"),
        "{text}"
    );
}
