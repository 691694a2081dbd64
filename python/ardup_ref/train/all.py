"""The whole training chain, each stage resumable and skipped when its output exists:

  collect  ardup-gpu sim collect --suite train            -> DATA/index.json
  vae      python -m ardup_ref.train vae                  -> RUNS/vae/vae.safetensors
  encode   frame latents (cached)                         -> RUNS/latents/frames.pt
  idm                                                     -> RUNS/idm/idm.safetensors
  label    ardup-gpu label on a hashed subset, in chunks  -> LABELS/chunk_NNN/*.mask.png
  active_region, planner, planner_no_ar                   -> RUNS/<model>/<model>.safetensors
  export   all finished models                            -> RUNS/weights/ (after every model)

Every stage runs as its own process, so each picks up the code as it is when the stage starts.
A stage that exits non-zero (a signal-triggered checkpoint gives 130) stops the chain; running
the same command again resumes it.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time
from pathlib import Path

PY_ROOT = Path(__file__).resolve().parents[2]  # the python/ folder


def log(msg: str) -> None:
    print(f"[{time.strftime('%Y-%m-%d %H:%M:%S')}] {msg}", flush=True)


def sh(cmd: list) -> int:
    log("$ " + " ".join(str(c) for c in cmd))
    env = dict(os.environ)
    env["PYTHONPATH"] = str(PY_ROOT) + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    return subprocess.run([str(c) for c in cmd], env=env).returncode


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m ardup_ref.train.all", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--bin", default=os.environ.get("ARDUP_BIN", "ardup-gpu"))
    ap.add_argument("--data", type=Path, default=Path("/work/data/train"))
    ap.add_argument("--labels", type=Path, default=Path("/work/data/train_labels"))
    ap.add_argument("--runs", type=Path, default=Path("/work/runs"))
    ap.add_argument("--config", type=Path, default=PY_ROOT / "scripts" / "train_all.json")
    ap.add_argument("--instances", type=int, default=2500, help="task instances to collect")
    ap.add_argument("--size", type=int, default=64)
    ap.add_argument("--label-clips", type=int, default=2500)
    ap.add_argument("--only", help="comma-separated stages to run (default: all)")
    args = ap.parse_args(argv)
    py = sys.executable
    train = [py, "-m", "ardup_ref.train"]
    common = ["--data", args.data, "--runs", args.runs, "--labels", args.labels, "--config", args.config]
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
                     "--size", args.size, "--seed", 0, "--out", args.data])),
        model_stage("vae"),
        ("encode", (args.runs / "latents" / "frames.pt").exists, lambda: sh(train + ["encode", *common])),
        model_stage("idm"),
        export_stage(),
        ("label", lambda: False,
         lambda: sh([py, "-m", "ardup_ref.train.label", "--data", args.data, "--labels", args.labels,
                     "--n", args.label_clips, "--bin", args.bin])),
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
        if code != 0:
            log(f"{name}: exit code {code}; stopping (rerun the same command to resume)")
            return code
        log(f"{name}: done in {(time.time() - t) / 60:.1f} min")
    log("all stages done")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
