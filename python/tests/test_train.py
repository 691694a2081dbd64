"""Training pipeline: losses fall, resume is exact, signals checkpoint, exports load strictly,
datasets are read and rejected with clear errors. Tiny configs, one thread, a few seconds."""

import json
import os
import signal

import numpy as np
import pytest
import torch
from safetensors.numpy import save_file

from ardup_ref import data as D
from ardup_ref.export import load_component
from ardup_ref.train.common import CHECKPOINT, STOPPED_EXIT, TrainConfig, Trainer, lr_at, read_log
from ardup_ref.train.configs import train_config
from ardup_ref.train.diffusion import DiffusionTask, scaled_config, unet_config
from ardup_ref.train.export_all import export_all
from ardup_ref.train.idm import FRAME_CHANNELS, IDMTask
from ardup_ref.train.run import save_atomic
from ardup_ref.train.vae import DecoderTask, VAETask, tiny_vae_config
from ardup_ref.vae import AutoencoderKL

S = 16  # frame side of the synthetic data (latents 4x4)


def synthetic_frames(n, seed=0):
    """Coloured squares on a grey table, u8 [n, S, S, 3]: learnable in a few steps."""
    g = np.random.default_rng(seed)
    f = np.full((n, S, S, 3), 128, np.uint8)
    for i in range(n):
        y, x = g.integers(0, S - 4, 2)
        f[i, y : y + 4, x : x + 4] = g.integers(0, 256, 3)
    return f


def latents(n, frames=7, hw=4, seed=0):
    g = torch.Generator().manual_seed(seed)
    base = torch.randn(n, 1, 4, hw, hw, generator=g)
    drift = torch.linspace(0, 1, frames).view(1, frames, 1, 1, 1)
    return base + drift * torch.randn(n, 1, 4, hw, hw, generator=g)


def decoder_task():
    frames = synthetic_frames(32)
    masks = np.zeros(frames.shape[:3], np.uint8)
    masks[:, 4:10, 4:10] = 1
    torch.manual_seed(5)
    return DecoderTask(AutoencoderKL(tiny_vae_config()), frames, D.active_images(frames, masks))


def tasks():
    n = 12
    z = latents(n)
    # Actions that the latent pairs determine: the mean latent change per channel.
    dz = (z[:, 1:] - z[:, :-1]).mean(dim=(-1, -2))
    acts = torch.cat([dz, torch.zeros(n, 6, 3)], dim=-1)
    text = torch.nn.functional.normalize(torch.randn(n, 384, generator=torch.Generator().manual_seed(2)), dim=-1)
    psi = unet_config("active_region", tiny=True)
    phi = unet_config("planner", tiny=True)
    phi_no = unet_config("planner_no_ar", tiny=True)
    return {
        "vae": VAETask(synthetic_frames(32), tiny_vae_config()),
        "vae_decoder": decoder_task(),
        "idm": IDMTask(z, acts, [0.0] * 7, [1.0] * 7, tiny=True),
        "active_region": DiffusionTask("active_region", psi, z[:, :1], [z[:, 0]], text),
        "planner": DiffusionTask("planner", phi, z[:, 1:], [z[:, 3], z[:, 0]], text),
        "planner_no_ar": DiffusionTask("planner_no_ar", phi_no, z[:, 1:], [z[:, 0]], text),
        "active_region_tokens": DiffusionTask("active_region", scaled_config(psi, {"text_ctx_dim": 384}), z[:, :1],
                                              [z[:, 0]], text, tokens=token_table(n)),
    }


def token_table(n, rows=3, width=5):
    """Token states of `rows` made-up instructions (row k has 2 + k real tokens) and each clip's row."""
    g = torch.Generator().manual_seed(4)
    mask = (torch.arange(width)[None] < torch.arange(2, 2 + rows)[:, None]).long()
    states = torch.randn(rows, width, 384, generator=g) * mask[..., None]
    return states, mask, torch.arange(n) % rows


def fixed_loss(task, model, seed=123, size=16):
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        return float(task.loss(model, task.batch(g, size), g))


def cfg(**kw):
    base = dict(steps=40, batch=8, lr=3e-3, warmup=5, precision="fp32", checkpoint_every=1000, log_every=5, threads=1)
    base.update(kw)
    return TrainConfig(**base)


@pytest.mark.parametrize("name", ["vae", "idm", "vae_decoder", "active_region", "planner", "planner_no_ar",
                                  "active_region_tokens"])
def test_a_few_steps_reduce_the_loss(tmp_path, name):
    task = tasks()[name]
    tr = Trainer(task, cfg(steps=40 if name != "planner" else 30), tmp_path, quiet=True)
    before = fixed_loss(task, tr.model)
    assert tr.fit() == 0
    after = fixed_loss(task, tr.model)
    assert after < 0.8 * before, (name, before, after)
    rows = read_log(tmp_path)
    assert rows[-1]["step"] == tr.cfg.steps and all(np.isfinite(r["loss"]) for r in rows)
    assert (tmp_path / "loss.png").stat().st_size > 1000


def test_token_conditioning_reads_the_tokens_and_drops_them_with_the_vector():
    task = tasks()["active_region_tokens"]
    model = task.build().eval()
    g = torch.Generator().manual_seed(0)
    task.p_uncond = 0.5
    x0, conds, text, t, a, s, noise, (tokens, mask) = task.batch(g, 64)
    dropped = text.abs().sum(1) == 0
    assert 0 < int(dropped.sum()) < 64
    assert torch.all(tokens[dropped] == 0) and torch.all(tokens[~dropped].abs().sum((1, 2)) > 0)
    assert torch.all(mask.sum(1) >= 2), "the key mask is kept when the text is dropped"
    x_t = a * x0 + s * noise
    from ardup_ref.unet import build_input

    with torch.no_grad():
        one = model(build_input(x_t, *conds), t, text_emb=text, text_tokens=tokens, text_mask=mask)
        other = model(build_input(x_t, *conds), t, text_emb=text, text_tokens=tokens.flip(0), text_mask=mask.flip(0))
    assert not torch.allclose(one, other), "the output must depend on the token states"
    n = len(task.target)
    with pytest.raises(ValueError, match="token states"):
        DiffusionTask("active_region", task.cfg, task.target, task.conds, task.text)
    with pytest.raises(ValueError, match="for 3 clips"):
        states, m, _ = token_table(n)
        DiffusionTask("active_region", task.cfg, task.target, task.conds, task.text, tokens=(states, m, torch.arange(3)))


def state_equal(a: dict, b: dict) -> bool:
    return a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


def test_resume_is_bit_exact_in_fp32(tmp_path):
    c = cfg(steps=8, lr=1e-3)
    straight = Trainer(tasks()["planner"], c, tmp_path / "a", quiet=True)
    straight.fit()
    first = Trainer(tasks()["planner"], c, tmp_path / "b", quiet=True)
    first.fit(steps=3)
    first.lock.release()  # as if its process had ended
    assert (tmp_path / "b" / CHECKPOINT).exists()
    resumed = Trainer(tasks()["planner"], c, tmp_path / "b", quiet=True)
    assert resumed.step == 3
    resumed.fit()
    assert state_equal(straight.model.state_dict(), resumed.model.state_dict())
    assert state_equal(straight.ema.model.state_dict(), resumed.ema.model.state_dict())
    sa, sb = straight.opt.state_dict()["state"], resumed.opt.state_dict()["state"]
    assert all(state_equal(sa[k], sb[k]) for k in sa)
    assert torch.equal(straight.gen.get_state(), resumed.gen.get_state())
    # The log has each step once.
    steps = [r["step"] for r in read_log(tmp_path / "b")]
    assert steps == sorted(set(steps))


def test_sigterm_checkpoints_and_exits_130(tmp_path):
    task = tasks()["idm"]
    real_loss = task.loss
    calls = []

    def loss_then_signal(model, batch, gen):
        calls.append(1)
        if len(calls) == 4:
            os.kill(os.getpid(), signal.SIGTERM)
        return real_loss(model, batch, gen)

    task.loss = loss_then_signal
    tr = Trainer(task, cfg(steps=50), tmp_path, quiet=True)
    assert tr.fit() == STOPPED_EXIT
    tr.lock.release()
    ck = torch.load(tmp_path / CHECKPOINT, weights_only=False)
    assert ck["step"] == 4
    assert Trainer(tasks()["idm"], cfg(steps=50), tmp_path, quiet=True).step == 4


def test_checkpoint_of_another_model_is_refused(tmp_path):
    first = Trainer(tasks()["idm"], cfg(steps=2), tmp_path, quiet=True)
    first.fit()
    first.lock.release()
    with pytest.raises(ValueError, match="checkpoint is for model 'idm'"):
        Trainer(tasks()["planner"], cfg(steps=2), tmp_path, quiet=True)


def test_bf16_step_runs_and_is_finite(tmp_path):
    tr = Trainer(tasks()["active_region"], cfg(steps=3, precision="bf16"), tmp_path, quiet=True)
    assert tr.fit() == 0
    assert all(torch.isfinite(p).all() for p in tr.model.parameters())


def test_lr_schedule_warms_up_then_decays():
    c = TrainConfig(steps=100, lr=1.0, warmup=10, min_lr_ratio=0.1)
    assert lr_at(c, 0) == pytest.approx(0.1)
    assert lr_at(c, 9) == pytest.approx(1.0)
    assert lr_at(c, 100) == pytest.approx(0.1)
    assert lr_at(c, 50) < lr_at(c, 20)


@pytest.mark.parametrize("dtype", ["f32", "f16"])
def test_export_round_trips_through_the_strict_loader(tmp_path, dtype):
    ts, built = tasks(), {}
    for name in ("vae", "idm", "planner", "planner_no_ar", "active_region"):
        model = built[name] = ts[name].build()
        if name == "vae":
            model.cfg.scaling_factor = 2.5
        (tmp_path / "runs" / name).mkdir(parents=True)
        save_atomic(tmp_path / "runs" / name / f"{name}.safetensors", model, "planner" if name.startswith("planner") else name)
    written = export_all(tmp_path / "runs", tmp_path / "w", dtype)
    assert set(written) == {"vae", "idm", "vae_decoder", "active_region", "planner", "planner_no_ar"}
    assert written["vae_decoder"] is None
    vae, meta = load_component(tmp_path / "w" / "vae.safetensors")
    assert json.loads(meta["config"])["scaling_factor"] == 2.5 and meta["dtype"] == dtype
    # A fine-tuned decoder, once trained, is the VAE that ships.
    tuned = ts["vae"].build()
    tuned.cfg.scaling_factor = 3.5
    (tmp_path / "runs" / "vae_decoder").mkdir()
    save_atomic(tmp_path / "runs" / "vae_decoder" / "vae_decoder.safetensors", tuned, "vae")
    export_all(tmp_path / "runs", tmp_path / "w", dtype)
    assert json.loads(load_component(tmp_path / "w" / "vae.safetensors")[1]["config"])["scaling_factor"] == 3.5
    planner, meta = load_component(tmp_path / "w" / "planner_no_ar.safetensors")
    assert planner.cfg.cond == ["x_t", "x0"] and planner.cfg.in_channels == 8 and meta["component"] == "planner"
    ref = built["idm"]
    idm, _ = load_component(tmp_path / "w" / "idm.safetensors")
    tol = 0 if dtype == "f32" else 1e-3
    for k, v in idm.state_dict().items():
        assert torch.allclose(v, ref.state_dict()[k].float(), atol=tol, rtol=tol), k


def test_default_configs_match_the_rust_defaults():
    """DefaultConfigs::ardup() in src/pipeline/models.rs."""
    psi, phi, no = (unet_config(n) for n in ("active_region", "planner", "planner_no_ar"))
    assert (psi.in_channels, psi.model_channels, psi.frames, psi.temporal_conv) == (8, 64, 1, False)
    assert (phi.in_channels, phi.model_channels, phi.frames, phi.temporal_conv) == (12, 32, 6, True)
    assert (no.in_channels, no.cond) == (8, ["x_t", "x0"])
    for c in (psi, phi, no):
        assert (c.objective, c.schedule, c.timesteps, c.text_emb_dim) == ("v", "cosine", 100, 384)
        assert (c.channel_mult, c.attention_ds, c.num_head_channels, c.norm_groups) == ([1, 2, 2], [2, 4], 32, 32)
    assert train_config("planner").steps == 16000


def test_train_config_file_overrides_and_rejects(tmp_path):
    p = tmp_path / "c.json"
    p.write_text(json.dumps({"vae": {"steps": 7, "clips": "all"}}))
    c = train_config("vae", p, batch=4)
    assert (c.steps, c.batch, c.extra) == (7, 4, {"clips": "all"})
    p.write_text("[1]")
    with pytest.raises(ValueError, match="expected a JSON object"):
        train_config("vae", p)
    with pytest.raises(ValueError, match="unknown model"):
        train_config("vea")


# ---------------------------------------------------------------------------
# data
# ---------------------------------------------------------------------------
def write_episode(path, task="stack-block", seed=1, step=0, frames=None, actions=None, size=S):
    frames = synthetic_frames(7, seed).reshape(7, S, S, 3) if frames is None else frames
    actions = np.arange(42, dtype=np.float32).reshape(6, 7) if actions is None else actions
    meta = {"format": "ardup-sim-episode", "version": 1, "task": task, "seed": seed, "step": step,
            "instruction": f"move the block {seed}", "size": size}
    save_file({"frames": frames, "actions": actions, "active_mask": np.ones((size, size), np.uint8),
               "object_ids": np.zeros((size, size), np.uint8)}, str(path), metadata={"episode": json.dumps(meta)})


def test_dataset_loads_episodes_labels_and_splits(tmp_path):
    for s in range(6):
        write_episode(tmp_path / f"t-s{s:06}-p00.safetensors", seed=s)
    lab = tmp_path / "labels"
    lab.mkdir()
    from PIL import Image

    m = np.zeros((S, S), np.uint8)
    m[2:5, 3:9] = 255
    Image.fromarray(m).save(lab / "t-s000002-p00.mask.png")
    ds = D.load_dataset(tmp_path, [lab])
    assert len(ds) == 6 and ds.frames.shape == (6, 7, S, S, 3) and ds.has_label.tolist() == [0, 0, 1, 0, 0, 0]
    assert ds.pseudo_masks[2].sum() == 18 and ds.instances[3] == "stack-block-s000003"
    o = D.active_images(ds.frames[2:3, 0], ds.pseudo_masks[2:3])
    assert (o[0][m == 0] == 255).all() and (o[0][m != 0] == ds.frames[2, 0][m != 0]).all()
    tr, va = D.split_indices([f"inst{i}" for i in range(400)])
    assert 5 <= len(va) <= 40 and len(set(tr) | set(va)) == 400
    files = [tmp_path / f"f{i}.safetensors" for i in range(50)]
    inst = [f"inst{i // 3}" for i in range(50)]
    small, big = D.label_subset(files, inst, 10), D.label_subset(files, inst, 20)
    assert big[:10] == small


def test_action_stats_floor_the_still_dimensions():
    a = np.zeros((4, 6, 7), np.float32)
    a[..., 0] = np.arange(24).reshape(4, 6)
    mean, std = D.action_stats(a)
    assert mean[0] == pytest.approx(11.5) and std[1] == D.MIN_ACTION_STD


def test_bad_episodes_are_named(tmp_path):
    write_episode(tmp_path / "a-s000001-p00.safetensors", actions=np.zeros((5, 7), np.float32))
    with pytest.raises(D.DataError, match=r"a-s000001-p00.safetensors: tensor `actions`: expected float32 \[6, 7\], found float32 \[5, 7\]"):
        D.load_dataset(tmp_path)
    (tmp_path / "a-s000001-p00.safetensors").write_bytes(b"not safetensors")
    with pytest.raises(D.DataError, match="not a readable safetensors file"):
        D.load_dataset(tmp_path)
    (tmp_path / "empty").mkdir()
    with pytest.raises(D.DataError, match="no episode files"):
        D.load_dataset(tmp_path / "empty")
    with pytest.raises(D.DataError, match="dataset folder not found"):
        D.load_dataset(tmp_path / "missing")


def test_a_run_folder_has_one_trainer_at_a_time(tmp_path):
    first = Trainer(tasks()["idm"], cfg(steps=2), tmp_path, quiet=True)
    with pytest.raises(ValueError, match=f"another process \\(pid {os.getpid()}\\) is using this run folder"):
        Trainer(tasks()["idm"], cfg(steps=2), tmp_path, quiet=True)
    first.lock.release()
    Trainer(tasks()["idm"], cfg(steps=2), tmp_path, quiet=True)


def test_label_stage_labels_a_subset_in_chunks_and_resumes(tmp_path, capsys):
    from ardup_ref.train import label

    data = tmp_path / "data"
    data.mkdir()
    for s in range(7):
        write_episode(data / f"t-s{s:06}-p00.safetensors", seed=s)
    # A stand-in for `ardup-gpu label DIR`: an empty mask beside every episode, and a call log.
    fake = tmp_path / "fake-label"
    calls = tmp_path / "calls"
    fake.write_text(f"#!/bin/sh\necho \"$2\" >> {calls}\nfor f in \"$2\"/*.safetensors; do : > \"${{f%.safetensors}}.mask.png\"; done\n")
    fake.chmod(0o755)
    args = ["--data", str(data), "--labels", str(tmp_path / "lab"), "--n", "5", "--chunk", "2", "--bin", str(fake)]
    assert label.main(args) == 0
    dirs = label.chunk_dirs(tmp_path / "lab")
    assert [d.name for d in dirs] == ["chunk_000", "chunk_001", "chunk_002"]
    assert sum(1 for d in dirs for p in d.glob("*.safetensors")) == 5
    assert len(calls.read_text().split()) == 3
    assert label.main(args) == 0  # every chunk done: nothing relabelled
    assert len(calls.read_text().split()) == 3


def test_cli_reports_a_missing_dataset(tmp_path, capsys):
    from ardup_ref.train.__main__ import main

    assert main(["vae", "--data", str(tmp_path / "nope"), "--run", str(tmp_path / "vae")]) == 2
    assert "nope: dataset folder not found" in capsys.readouterr().err


def test_edge_term_is_zero_for_a_perfect_reconstruction_and_sees_blur():
    from ardup_ref.train.vae import edge_l1

    x = torch.from_numpy(synthetic_frames(2)).permute(0, 3, 1, 2).float() / 127.5 - 1
    blurred = torch.nn.functional.avg_pool2d(x, 3, stride=1, padding=1, count_include_pad=False)
    assert edge_l1(x, x) == 0
    assert edge_l1(blurred, x) > 0.01
    task = VAETask(synthetic_frames(8), tiny_vae_config(), edge_weight=1.0)
    model = task.build()
    g = torch.Generator().manual_seed(0)
    with_edge = task.loss(model, task.batch(g, 4), g)
    task.edge_weight = 0.0
    g = torch.Generator().manual_seed(0)
    assert with_edge > task.loss(model, task.batch(g, 4), g)


def test_foreground_weight_marks_objects_and_raises_the_cost_of_losing_them():
    from ardup_ref.train.vae import foreground_mask

    x = torch.full((1, 3, 16, 16), -0.6)
    x[:, 0, 4:7, 4:7] = 0.9  # a red 3x3 block on the table
    m = foreground_mask(x)
    assert m.shape == (1, 1, 16, 16)
    assert m.sum() == 9 and m[0, 0, 5, 5] == 1 and m[0, 0, 0, 0] == 0
    table_only = torch.full_like(x, -0.6)  # the block decoded as table
    err = (table_only - x).abs()
    plain = err.mean()
    w = 1.0 + 10.0 * m
    weighted = (err * w).mean() / w.mean()
    assert weighted > 5 * plain
    task = VAETask(synthetic_frames(8), tiny_vae_config(), fg_weight=10.0)
    assert task.summary()["fg_weight"] == 10.0
    model = task.build()
    g = torch.Generator().manual_seed(0)
    assert torch.isfinite(task.loss(model, task.batch(g, 4), g))


def test_object_centred_crops_contain_the_object_and_shrink_the_latent():
    from ardup_ref.train.vae import crop_windows

    x = torch.full((6, 3, 32, 32), -0.6)
    x[:, 1, 26:29, 2:5] = 0.9  # a green block near the bottom-left corner
    x[5] = -0.6  # one frame of bare table: falls back to a uniform window
    g = torch.Generator().manual_seed(0)
    crops = crop_windows(x, 8, 1.0, g)
    assert crops.shape == (6, 3, 8, 8)
    for c in crops[:5]:
        assert (c[1] > 0).sum() == 9  # the whole block, clamped inside the frame
    task = VAETask(synthetic_frames(8), tiny_vae_config(), fg_weight=10.0, crop=8, crop_fg=0.5)
    xb, noise = task.batch(g, 4)
    f = tiny_vae_config().downsample_factor
    assert xb.shape[-2:] == (8, 8) and noise.shape[-2:] == (8 // f, 8 // f)
    assert torch.isfinite(task.loss(task.build(), (xb, noise), g))
    with pytest.raises(ValueError, match="multiple of the downsample factor"):
        VAETask(synthetic_frames(8), tiny_vae_config(), crop=f + 1)


def test_auto_precision_is_fp32_without_avx512(monkeypatch):
    from ardup_ref.train.common import resolve_precision

    monkeypatch.setattr(torch.backends.cpu, "get_cpu_capability", lambda: "AVX2")
    assert resolve_precision("auto") == "fp32"
    monkeypatch.setattr(torch.backends.cpu, "get_cpu_capability", lambda: "AVX512")
    assert resolve_precision("auto") == "bf16"
    assert resolve_precision("fp32") == "fp32"


def test_full_frame_steps_keep_the_pixel_count_of_a_crop_step():
    f = tiny_vae_config().downsample_factor
    task = VAETask(synthetic_frames(8), tiny_vae_config(), crop=S // 2, full_frac=1.0)
    g = torch.Generator().manual_seed(0)
    x, noise = task.batch(g, 8)
    assert x.shape == (2, 3, S, S) and noise.shape[-2:] == (S // f, S // f)
    task.full_frac = 0.0
    x, _ = task.batch(g, 8)
    assert x.shape == (8, 3, S // 2, S // 2)
    with pytest.raises(ValueError, match="full_frac"):
        VAETask(synthetic_frames(8), tiny_vae_config(), crop=S // 2, full_frac=1.5)


def test_dataset_label_names_the_collect_command_not_the_folder(tmp_path):
    from ardup_ref.train.run import dataset_label

    root = tmp_path / "somewhere" / "train"
    root.mkdir(parents=True)
    (root / "index.json").write_text(json.dumps(
        {"suite": "train", "instances": 25, "size": 64, "seed": 3, "episodes": 101}))
    label = dataset_label(root)
    assert label == "ardup-gpu sim collect --suite train --episodes 25 --size 64 --seed 3 (101 clips)"
    assert str(tmp_path) not in label
    assert str(tmp_path) not in dataset_label(tmp_path / "missing")


def test_device_auto_falls_back_to_cpu_and_bad_names_are_refused(monkeypatch):
    from ardup_ref.train.common import resolve_device, resolve_precision

    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    if getattr(torch.backends, "mps", None) is not None:
        monkeypatch.setattr(torch.backends.mps, "is_available", lambda: False)
    assert resolve_device("auto") == torch.device("cpu")
    assert resolve_device("cpu") == torch.device("cpu")
    with pytest.raises(ValueError, match="no CUDA device"):
        resolve_device("cuda")
    with pytest.raises(ValueError, match="'gpu0'"):
        resolve_device("gpu0")
    monkeypatch.setattr(torch.cuda, "is_bf16_supported", lambda: True)
    assert resolve_precision("auto", torch.device("cuda")) == "bf16"
    monkeypatch.setattr(torch.cuda, "is_bf16_supported", lambda: False)
    assert resolve_precision("auto", torch.device("cuda")) == "fp32"


@pytest.mark.parametrize("name", ["vae", "idm", "vae_decoder", "active_region", "planner", "planner_no_ar",
                                  "active_region_tokens"])
def test_batches_are_device_free_tensors_that_the_trainer_can_move(name):
    """Every task's batch holds only tensors (nested in tuples), drawn on the CPU; moved to
    another device (meta: shapes only) they keep their structure, so the loss can run there."""
    from ardup_ref.train.common import to_device

    task = tasks()[name]
    batch = task.batch(torch.Generator().manual_seed(0), 4)
    assert to_device(batch, torch.device("cpu")) is batch

    def leaves(b):
        if isinstance(b, (tuple, list)):
            return [x for e in b for x in leaves(e)]
        return [b]

    cpu = leaves(batch)
    assert cpu and all(isinstance(t, torch.Tensor) and t.device.type == "cpu" for t in cpu)
    moved = leaves(to_device(batch, torch.device("meta")))
    assert [t.shape for t in moved] == [t.shape for t in cpu]
    assert all(t.device.type == "meta" for t in moved)
    model = task.build().to("meta")
    assert task.loss(model, to_device(batch, torch.device("meta")), None).device.type == "meta"


def test_final_model_is_a_cpu_copy_of_the_ema(tmp_path):
    task = tasks()["idm"]
    tr = Trainer(task, cfg(steps=3, device="cpu"), tmp_path / "run", quiet=True)
    assert tr.fit() == 0
    m = tr.final_model()
    assert not m.training and m is not tr.ema.model
    for a, b in zip(m.state_dict().values(), tr.ema.model.state_dict().values()):
        assert torch.equal(a, b) and a.device.type == "cpu"


def test_unet_overrides_scale_the_architecture_and_refuse_the_fixed_fields():
    from ardup_ref.train.diffusion import scaled_config
    from ardup_ref.unet import UNet

    base = unet_config("planner")
    big = scaled_config(base, {"model_channels": 64, "channel_mult": [1, 2, 4], "num_res_blocks": 2})
    assert (big.model_channels, big.channel_mult, big.num_res_blocks) == (64, [1, 2, 4], 2)
    assert (big.in_channels, big.frames, big.cond, big.timesteps) == (base.in_channels, 6, base.cond, 100)
    n = lambda c: sum(p.numel() for p in UNet(c).parameters())  # noqa: E731
    assert n(big) > 4 * n(base)
    assert scaled_config(base, None) is base
    with pytest.raises(ValueError, match="frames cannot be changed"):
        scaled_config(base, {"frames": 8})
    with pytest.raises(ValueError, match="multiple of norm_groups"):
        scaled_config(base, {"model_channels": 48})


def test_decoder_fine_tune_leaves_the_encoder_bit_identical(tmp_path):
    """Every latent model lives in the encoder's latent space: only the decoder may move."""
    task = decoder_task()
    tr = Trainer(task, cfg(steps=6), tmp_path / "run", quiet=True)
    assert tr.fit() == 0
    before, after = task.base.state_dict(), tr.final_model().state_dict()
    moved = {k for k in before if not torch.equal(before[k], after[k])}
    assert moved and all(k.startswith(("decoder.", "post_quant_conv.")) for k in moved), sorted(moved)
    with pytest.raises(ValueError, match="no active-region images"):
        DecoderTask(task.base, synthetic_frames(2), np.zeros((0, S, S, 3), np.uint8))


def _home_clips(n=5, seed=0):
    """Clips that leave HOME and come back, like the oracle's: six random deltas summing to 0."""
    g = np.random.default_rng(seed)
    a = g.normal(0, 0.05, (n, 6, 7)).astype(np.float32)
    a[..., 3:5] = 0
    a[:, -1, :6] = -a[:, :-1, :6].sum(1)
    a[..., 6] = (g.random((n, 6)) > 0.5).astype(np.float32)
    return a


def test_tool_poses_and_pose_actions_are_inverse():
    a = _home_clips()
    p = D.tool_poses(a)
    assert torch.allclose(p[:, -1, :3], torch.tensor(D.HOME_POSE[:3]), atol=1e-6)
    assert torch.allclose(p[:, 0, :6], torch.tensor(D.HOME_POSE[:6]) + torch.from_numpy(a[:, 0, :6]), atol=1e-6)
    assert torch.allclose(D.pose_actions(p), torch.from_numpy(a), atol=1e-6)
    # A pose error stays one error: it does not carry into the next step's position.
    q = p.clone()
    q[:, 2, 0] += 0.01
    executed = D.tool_poses(D.pose_actions(q))
    assert torch.allclose(executed[:, 3:], p[:, 3:], atol=1e-6)


def _primitive_poses(pick=(0.1, 0.3, 0.02), place=(0.35, 0.2, 0.05), turn=0.4):
    """The six poses of src/sim/primitive.rs `PickPlace::keys` from HOME."""
    h = D.HOVER
    return torch.tensor([[
        [pick[0], pick[1], h, 0, 0, 0, 0], [*pick, 0, 0, 0, 1], [pick[0], pick[1], h, 0, 0, 0, 1],
        [place[0], place[1], h, 0, 0, turn, 1], [*place, 0, 0, turn, 0], [*D.HOME_POSE[:3], 0, 0, 0, 0],
    ]], dtype=torch.float32)


def test_pick_place_decoding_reproduces_the_primitive_and_averages_its_frames():
    acts = D.pose_actions(_primitive_poses())
    assert torch.allclose(D.pick_place_actions(acts), acts, atol=1e-6)
    noisy = _primitive_poses()
    noisy[0, 0, 0] += 0.009  # the approach frame reads the pick 9 mm off in x
    noisy[0, 2, 6] = 0.0  # and suction wrong at the lift
    got = D.tool_poses(D.pick_place_actions(D.pose_actions(noisy)))
    assert abs(float(got[0, D.GRASP_FRAME - 1, 0]) - (0.1 + 0.003)) < 1e-6
    assert got[0, :, 6].tolist() == [0.0, 1.0, 1.0, 1.0, 0.0, 0.0]
    assert torch.allclose(got[0, 3:, :3], _primitive_poses()[0, 3:, :3], atol=1e-6)


def test_pose_targets_refuse_clips_that_do_not_start_at_home():
    a = _home_clips()
    a[1, 0, 0] += 0.02
    with pytest.raises(D.DataError, match="1 of 5 clips"):
        IDMTask(torch.zeros(5, 7, 4, 8, 8), torch.from_numpy(a), [0.0] * 7, [1.0] * 7, tiny=True, target="pose")


def test_pose_idm_plans_actions_that_reach_its_poses():
    a = _home_clips(n=3)
    task = IDMTask(torch.randn(3, 7, 4, 8, 8), torch.from_numpy(a), [0.0] * 7, [1.0] * 7, tiny=True, target="pose")
    assert task.cfg.target == "pose" and task.cfg.action_names[0] == "x"
    assert torch.allclose(task.target, D.tool_poses(a))  # mean 0, std 1: the poses themselves
    model = task.build().eval()
    with torch.no_grad():
        z = task.z
        pairs = torch.stack([z[:, :-1], z[:, 1:]], 2).flatten(0, 1)
        poses = model.denormalize(model(pairs)).reshape(3, 6, 7)
        start = (0.1, 0.2, 0.15, 0.0, 0.0, 0.3, 0.0)
        acts = model.plan_actions(z, start=start)
    assert torch.allclose(D.tool_poses(acts, start), poses, atol=1e-5)
    m = task.evaluate(model, task.z, torch.from_numpy(a))
    assert m["target"] == "pose" and set(m["tip_error"]) == {"grasp", "release"}
    with pytest.raises(ValueError, match="expected 'delta' or 'pose'"):
        IDMTask(task.z, torch.from_numpy(a), [0.0] * 7, [1.0] * 7, tiny=True, target="joint")


def test_frame_idm_reads_u8_frames_as_rgb_in_unit_range():
    a = _home_clips(n=3)
    frames = torch.randint(0, 256, (3, 7, 16, 16, 3), dtype=torch.uint8, generator=torch.Generator().manual_seed(4))
    task = IDMTask(frames, torch.from_numpy(a), [0.0] * 7, [1.0] * 7, tiny=True, target="pose")
    assert task.cfg.latent_channels == 3 and task.cfg.latent_size == [16, 16]
    assert task.cfg.input == "frames"
    assert task.z.dtype == torch.uint8  # kept compact; converted per batch
    pair, _ = task.batch(torch.Generator().manual_seed(0), 5)
    assert pair.shape == (5, 2, 3, 16, 16) and pair.dtype == torch.float32
    assert float(pair.min()) >= -1.0 and float(pair.max()) <= 1.0
    # Pixel (y, x) = (2, 3), channel 1 of frame 0 of clip 0, lands at [c, y, x].
    x = D.to_unit_range(frames)
    assert torch.equal(D.from_unit_range(x), frames)  # the levels survive the round trip
    assert x.shape == (3, 7, 3, 16, 16)
    assert float(x[0, 0, 1, 2, 3]) == pytest.approx(float(frames[0, 0, 2, 3, 1]) / 127.5 - 1.0)
    full = IDMTask(frames, torch.from_numpy(a), [0.0] * 7, [1.0] * 7, target="pose")
    assert full.cfg.channels == FRAME_CHANNELS
    m = task.evaluate(task.build().eval(), frames, torch.from_numpy(a))
    assert set(m["tip_error"]) == {"grasp", "release"}


def test_first_frame_idm_reads_x0_beside_every_pair():
    a = _home_clips(n=3)
    frames = torch.randint(0, 256, (3, 7, 16, 16, 3), dtype=torch.uint8, generator=torch.Generator().manual_seed(5))
    task = IDMTask(frames, torch.from_numpy(a), [0.0] * 7, [1.0] * 7, tiny=True, target="pose", first_frame=True)
    assert task.cfg.first_frame and task.cfg.frames_in == 3
    assert task.cfg.to_dict()["first_frame"] is True
    gen = torch.Generator().manual_seed(0)
    state = gen.get_state()
    triple, _ = task.batch(gen, 5)
    assert triple.shape == (5, 3, 3, 16, 16)
    # The batch draws the same clips and steps as a pair IDM's: its first frame is the clip's x0.
    gen.set_state(state)
    clip = torch.randint(0, 3, (5,), generator=gen)
    t = torch.randint(0, 6, (5,), generator=gen)
    x = D.to_unit_range(frames)
    assert torch.equal(triple[:, 0], x[clip, 0]) and torch.equal(triple[:, 2], x[clip, t + 1])
    model = task.build().eval()
    assert model.stem.in_channels == 9
    with torch.no_grad():
        acts = model.plan_actions(x)
        # x0 matters: another first frame changes the actions.
        other = x.clone()
        other[:, 0] = -other[:, 0]
        assert not torch.allclose(model.plan_actions(other), acts)
    assert acts.shape == (3, 6, 7)
    with pytest.raises(AssertionError, match="3 frames per action"):
        model(triple[:, 1:])
    assert "first_frame" not in IDMTask(frames, torch.from_numpy(a), [0.0] * 7, [1.0] * 7, tiny=True,
                                        target="pose").cfg.to_dict()
    m = task.evaluate(model, frames, torch.from_numpy(a))
    assert set(m["tip_error"]) == {"grasp", "release"}


def test_roundtrip_frames_keep_x0_and_reconstruct_the_rest(tmp_path):
    from types import SimpleNamespace

    from ardup_ref.export import save_component
    from ardup_ref.train.prep import roundtrip_frames
    from ardup_ref.train.vae import reconstruct

    torch.manual_seed(3)
    vae = AutoencoderKL(tiny_vae_config())
    save_component(tmp_path / "vae.safetensors", vae, "vae")
    vae, _ = load_component(tmp_path / "vae.safetensors")
    frames = np.random.default_rng(0).integers(0, 256, (2, 7, 16, 16, 3), dtype=np.uint8)
    ds = SimpleNamespace(frames=frames, files=["a.safetensors", "b.safetensors"])
    cache = tmp_path / "roundtrip.pt"
    out = roundtrip_frames(ds, tmp_path / "vae.safetensors", cache, bf16=False)
    assert out.shape == frames.shape and out.dtype == torch.uint8
    assert torch.equal(out[:, 0], torch.from_numpy(frames[:, 0]))  # x0 as recorded
    rec = reconstruct(vae, frames[1, 3:4])
    want = D.from_unit_range(rec)[0]
    assert torch.equal(out[1, 3], want)
    assert not torch.equal(out[:, 1:], torch.from_numpy(frames[:, 1:]))
    # The cache serves the same clips (no VAE is even loaded), in any order.
    import ardup_ref.train.prep as prep

    real_load = prep.load_vae

    def no_vae(path):
        raise AssertionError("the cache should have served these clips")

    prep.load_vae = no_vae
    try:
        again = roundtrip_frames(SimpleNamespace(frames=frames[::-1].copy(), files=ds.files[::-1]),
                                 tmp_path / "vae.safetensors", cache, bf16=False)
        assert torch.equal(again, out.flip(0))
    finally:
        prep.load_vae = real_load
    # A clip whose frames changed under the same name is recomputed, not served stale.
    changed = frames.copy()
    changed[1, 1:] = 255 - changed[1, 1:]
    other = roundtrip_frames(SimpleNamespace(frames=changed, files=ds.files), tmp_path / "vae.safetensors", cache, bf16=False)
    assert torch.equal(other[0], out[0]) and not torch.equal(other[1], out[1])


def test_a_grown_or_interrupted_cache_computes_only_the_clips_it_lacks(tmp_path):
    from types import SimpleNamespace

    from ardup_ref.train.prep import _cached

    frames = np.random.default_rng(1).integers(0, 256, (5, 7, 4, 4, 3), dtype=np.uint8)
    names = [f"c{i}.safetensors" for i in range(5)]
    cache = tmp_path / "c.pt"
    asked = []

    def compute(idx):
        asked.append(list(idx))
        if len(asked) == 2 and fail:
            raise KeyboardInterrupt
        return torch.from_numpy(frames[idx].astype(np.float32).sum(axis=(1, 2, 3, 4)))

    fail = True
    with pytest.raises(KeyboardInterrupt):
        _cached(cache, SimpleNamespace(frames=frames[:3], files=names[:3]), "s", "v", compute, chunk=2)
    assert asked == [[0, 1], [2]]
    fail, asked[:] = False, []
    want = torch.from_numpy(frames.astype(np.float32).sum(axis=(1, 2, 3, 4)))
    got = _cached(cache, SimpleNamespace(frames=frames, files=names), "s", "v", compute, chunk=2)
    assert asked == [[2, 3], [4]] and torch.equal(got, want)
    asked[:] = []
    assert torch.equal(_cached(cache, SimpleNamespace(frames=frames, files=names), "s", "v", compute), want)
    assert asked == []
    # Another stamp (another VAE) recomputes everything.
    _cached(cache, SimpleNamespace(frames=frames, files=names), "t", "v", compute, chunk=8)
    assert asked == [[0, 1, 2, 3, 4]]
    # So does other content keyed beside the frames (a clip's mask): only the changed clip.
    masks = np.zeros((5, 4, 4), np.uint8)
    _cached(cache, SimpleNamespace(frames=frames, files=names), "t", "v", compute, extra=masks)
    asked[:] = []
    masks[3, 1, 1] = 1
    _cached(cache, SimpleNamespace(frames=frames, files=names), "t", "v", compute, extra=masks)
    assert asked == [[3]]


def _rank_worker(rank, world, port, name, run, steps):
    """One torchrun-like rank (env:// rendezvous on localhost, gloo): trains `name` into `run`."""
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), RANK=str(rank), WORLD_SIZE=str(world),
                      LOCAL_RANK=str(rank))
    torch.set_num_threads(1)
    import torch.distributed as dist

    tr = Trainer(tasks()[name], cfg(steps=steps, log_every=1), run, quiet=True)
    assert tr.fit() == 0
    grads = _global_gradient(tr)
    if rank == 0:
        torch.save(grads, os.path.join(run, "gradient.pt"))
    dist.destroy_process_group()


def _global_gradient(tr) -> dict:
    """The averaged gradient of one fixed batch at the trainer's weights (its share per rank)."""
    g = torch.Generator().manual_seed(123)
    batch, weight = tr.dp.shard(tr.task.batch(g, tr.cfg.batch))
    tr.model.zero_grad(set_to_none=True)
    (tr.task.loss(tr.model, batch, g) * weight).backward()
    tr.dp.average_gradients(tr.model.parameters())
    return {k: p.grad.clone() for k, p in tr.model.named_parameters() if p.grad is not None}


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.parametrize("name", ["idm", "planner"])
def test_two_gloo_ranks_train_like_one_process(tmp_path, name):
    """Data parallel (torchrun, 2 gloo ranks): each rank takes half of every global batch and
    the gradients are averaged, so the per-step losses and the gradients equal one process
    training on the whole batch, within float summation order. (Weights are not compared: AdamW
    turns the float noise of gradients that are zero in exact arithmetic, such as a bias just
    before a group norm, into steps of size lr.)"""
    import torch.multiprocessing as mp

    steps = 6
    one = Trainer(tasks()[name], cfg(steps=steps, log_every=1), tmp_path / "one", quiet=True)
    assert one.fit() == 0
    mp.spawn(_rank_worker, args=(2, _free_port(), name, str(tmp_path / "two"), steps), nprocs=2, join=True)
    a, b = read_log(tmp_path / "one"), read_log(tmp_path / "two")
    assert [r["step"] for r in b] == list(range(1, steps + 1)), "rank 0 logs each step once"
    for ra, rb in zip(a, b):
        assert rb["loss"] == pytest.approx(ra["loss"], rel=1e-5, abs=1e-7), (ra, rb)
    # The averaged gradient of a fixed batch, at the weights each run reached.
    one.model.load_state_dict(torch.load(tmp_path / "two" / "checkpoint.pt", weights_only=False)["model"])
    want, got = _global_gradient(one), torch.load(tmp_path / "two" / "gradient.pt")
    assert want.keys() == got.keys()
    scale = max(float(v.abs().max()) for v in want.values())
    for k, v in want.items():
        torch.testing.assert_close(got[k], v, rtol=1e-4, atol=1e-6 * scale, msg=k)
    assert json.loads((tmp_path / "two" / "config.json").read_text())["ranks"] == 2
    # The job's checkpoint resumes in one process, at the step it reached.
    assert Trainer(tasks()[name], cfg(steps=steps), tmp_path / "two", quiet=True).step == steps


def test_a_batch_too_small_for_the_ranks_is_refused():
    from ardup_ref.train.distributed import DataParallel

    dp = DataParallel(rank=0, world=4)
    with pytest.raises(ValueError, match="--batch >= 4"):
        dp.shard((torch.zeros(2, 3), torch.zeros(2)))
    part, w = DataParallel(rank=1, world=2).shard((torch.arange(5.0), (torch.arange(5.0) * 2,)))
    assert part[0].tolist() == [2.0, 3.0, 4.0] and part[1][0].tolist() == [4.0, 6.0, 8.0] and w == pytest.approx(1.2)
