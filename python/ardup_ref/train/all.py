"""The whole training chain, each stage resumable and skipped when its output exists:

  collect  ardup-gpu sim collect --suite train            -> DATA/index.json
  vae      python -m ardup_ref.train vae                  -> RUNS/vae/vae.safetensors
  encode   frame latents (cached)                         -> RUNS/latents/frames.pt
  idm                                                     -> RUNS/idm/idm.safetensors
  label    ardup-gpu label on a hashed subset, in chunks  -> LABELS/chunk_NNN/*.mask.png
  vae_decoder  the VAE's decoder fine-tuned on o images   -> RUNS/vae_decoder/vae_decoder.safetensors
  active_region, planner, planner_no_ar                   -> RUNS/<model>/<model>.safetensors
  export   all finished models                            -> RUNS/weights/ (after every model)

Every stage runs as its own process, so each picks up the code as it is when the stage starts.
A stage that exits non-zero (a signal-triggered checkpoint gives 130) stops the chain; running
the same command again resumes it.
"""

from __future__ import annotations

import argparse
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

PY_ROOT = Path(__file__).resolve().parents[2]  # the python/ folder


def log(msg: str) -> None:
    print(f"[{time.strftime('%Y-%m-%d %H:%M:%S')}] {msg}", flush=True)


def sh(cmd: list) -> int:
    """Runs one stage; SIGTERM/SIGINT to the driver go on to the stage, which checkpoints and
    exits 130, so `kill DRIVER_PID` stops the chain cleanly."""
    log("$ " + " ".join(str(c) for c in cmd))
    env = dict(os.environ)
    env["PYTHONPATH"] = str(PY_ROOT) + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    child = subprocess.Popen([str(c) for c in cmd], env=env)

    def forward(signum, _frame):
        child.send_signal(signum)

    old = {s: signal.signal(s, forward) for s in (signal.SIGTERM, signal.SIGINT)}
    try:
        return child.wait()
    finally:
        for s, h in old.items():
            signal.signal(s, h)


def print_status(args) -> int:
    """One line per stage: done, or step/steps, loss, s/step (median of the last log rows), ETA."""
    import json
    import statistics

    from .common import read_log
    from .configs import train_config
    from .label import chunk_dirs

    print(f"collect: {'done' if (args.data / 'index.json').exists() else 'not started'}")
    for name in ("vae", "idm", "vae_decoder", "active_region", "planner", "planner_no_ar"):
        run = args.runs / name
        if (run / f"{name}.safetensors").exists():
            m = run / "metrics.json"
            metrics = json.dumps(json.loads(m.read_text())) if m.exists() else ""
            print(f"{name}: done {metrics}")
        elif not read_log(run):
            print(f"{name}: not started")
        else:
            rows = read_log(run)
            steps = train_config(name, args.config if args.config.exists() else None).steps
            sps = statistics.median(r["s_per_step"] for r in rows[-8:])
            last = rows[-1]
            print(f"{name}: step {last['step']}/{steps} loss {last['loss']:.4f} {sps:.2f} s/step "
                  f"({last.get('threads', '?')} threads), ETA {(steps - last['step']) * sps / 3600:.1f} h at that rate")
        if name == "vae":
            print(f"encode: {'done' if (args.runs / 'latents' / 'frames.pt').exists() else 'not done'}")
    dirs = chunk_dirs(args.labels)
    n = sum(1 for d in dirs for p in d.glob("*.mask.png"))
    total = sum(1 for d in dirs for p in d.glob("*.safetensors"))
    print(f"label: {n}/{total or args.label_clips} clips labelled")
    print(json.dumps({"runs": str(args.runs), "data": str(args.data), "labels": str(args.labels)}))
    return 0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m ardup_ref.train.all", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--bin", default=os.environ.get("ARDUP_BIN", "ardup-gpu"))
    # The collected clips (about 1 GB, regenerated bit for bit by the collect stage in under a
    # minute) live outside the repository: --data or ARDUP_DATA_ROOT/train. Runs default to the
    # committed python/runs, because a session's machine does not outlast it: finished models,
    # their logs and the label masks are committed there (python/runs/.gitignore), and a fresh
    # checkout resumes the chain at the first unfinished stage.
    data_root = os.environ.get("ARDUP_DATA_ROOT")
    runs = Path(os.environ.get("ARDUP_RUNS") or PY_ROOT / "runs")
    ap.add_argument("--data", type=Path, default=Path(data_root) / "train" if data_root else None)
    ap.add_argument("--runs", type=Path, default=runs)
    # The committed runs were trained on data collected before `--rules` existed, which
    # `strict` regenerates (the same frames and actions; the metadata now names the rules);
    # `cliport` gives CLIPort's tiled Pack Pair scenes.
    ap.add_argument("--rules", choices=["strict", "cliport"], default="strict",
                    help="simulator rules of the collect stage")
    ap.add_argument("--labels", type=Path, default=None, help="label chunks (default: RUNS/labels)")
    ap.add_argument("--config", type=Path, default=PY_ROOT / "scripts" / "train_all.json")
    ap.add_argument("--instances", type=int, default=2500, help="task instances to collect")
    ap.add_argument("--size", type=int, default=64)
    ap.add_argument("--label-clips", type=int, default=2500)
    ap.add_argument("--only", help="comma-separated stages to run (default: all)")
    ap.add_argument("--device", help="training device for every model (default: each config's, auto)")
    ap.add_argument("--status", action="store_true", help="print each stage's progress and ETA, run nothing")
    args = ap.parse_args(argv)
    if args.labels is None:
        args.labels = args.runs / "labels"
    if args.data is None:
        ap.error("--data not given: pass it, or set ARDUP_DATA_ROOT")
    if args.status:
        return print_status(args)
    py = sys.executable
    train = [py, "-m", "ardup_ref.train"]
    common = ["--data", args.data, "--runs", args.runs, "--labels", args.labels, "--config", args.config]
    if args.device:
        common += ["--device", args.device]
    only = set(args.only.split(",")) if args.only else None
    from .common import RunLock

    try:
        lock = RunLock(args.runs).acquire()  # noqa: F841 - held until the driver exits
    except ValueError as e:
        log(f"error: {e}: is train_all already running?")
        return 2

    def model_stage(name):
        out = args.runs / name / f"{name}.safetensors"
        return (name, out.exists, lambda: sh(train + [name, *common, "--run", args.runs / name]))

    def export_stage():
        return ("export", lambda: False, lambda: sh(train + ["export", "--runs", args.runs, "--out", args.runs / "weights"]))

    stages = [
        ("collect", (args.data / "index.json").exists,
         lambda: sh([args.bin, "sim", "collect", "--suite", "train", "--episodes", args.instances,
                     "--size", args.size, "--seed", 0, "--rules", args.rules,
                     "--out", args.data])),
        model_stage("vae"),
        ("encode", (args.runs / "latents" / "frames.pt").exists, lambda: sh(train + ["encode", *common])),
        model_stage("idm"),
        export_stage(),
        ("label", lambda: False,
         lambda: sh([py, "-m", "ardup_ref.train.label", "--data", args.data, "--labels", args.labels,
                     "--n", args.label_clips, "--bin", args.bin])),
        model_stage("vae_decoder"),
        export_stage(),
        model_stage("active_region"),
        model_stage("planner"),
        export_stage(),
        model_stage("planner_no_ar"),
        export_stage(),
    ]
    for name, done, run in stages:
        if only is not None and name not in only:
            continue
        if done():
            log(f"{name}: output exists, skipped")
            continue
        t = time.time()
        code = run()
        if code < 0:  # killed by a signal before it could checkpoint
            code = 128 - code
        if code != 0:
            log(f"{name}: exit code {code}; stopping (rerun the same command to resume)")
            return code
        log(f"{name}: done in {(time.time() - t) / 60:.1f} min")
    log("all stages done")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
