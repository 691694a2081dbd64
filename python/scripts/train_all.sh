#!/usr/bin/env bash
# The whole ARDuP training chain (python/ardup_ref/train/all.py): collect, vae, encode, idm,
# label, active_region, planner, planner_no_ar, export. Every stage resumes, and is skipped
# when its output exists: rerun the same command after an interruption.
#
#   ARDUP_DATA_ROOT=DATA PYTHON=venv/bin/python ARDUP_BIN=target/release/ardup-gpu \
#     nohup nice -n 19 python/scripts/train_all.sh >> DATA/train_all.log 2>&1 &
#
# ARDUP_DATA_ROOT: holds train/ (sim collect, regenerable). ARDUP_RUNS: one folder per model and
# labels/ (default: the committed python/runs; commit what its .gitignore lets through after a
# stage finishes, so the next checkout resumes there). Or --data, --labels, --runs.
# PYTHON: an interpreter with torch (default: python/.venv/bin/python, else python3).
# ARDUP_BIN: the ardup-gpu binary (default: target/release/ardup-gpu, else ardup-gpu on PATH).
# Extra arguments go to the driver (--data, --labels, --runs, --config, --only, ...);
# `train_all.sh --status` prints each stage's progress and ETA and runs nothing.
set -euo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"   # python/
repo="$(dirname "$here")"
if [[ -z "${PYTHON:-}" ]]; then
  if [[ -x "$here/.venv/bin/python" ]]; then PYTHON="$here/.venv/bin/python"; else PYTHON=python3; fi
fi
if [[ -z "${ARDUP_BIN:-}" ]]; then
  if [[ -x "$repo/target/release/ardup-gpu" ]]; then ARDUP_BIN="$repo/target/release/ardup-gpu"; else ARDUP_BIN=ardup-gpu; fi
fi
export ARDUP_BIN
# Mesa's lavapipe warns without a runtime dir; the label stage runs on it.
export XDG_RUNTIME_DIR="${XDG_RUNTIME_DIR:-$(mktemp -d)}"
export PYTHONPATH="$here${PYTHONPATH:+:$PYTHONPATH}"
# With the kernel's autogroup scheduler (sched_autogroup_enabled=1), `nice` only ranks processes
# inside one session: a job started with nohup/setsid still takes a full share of the cores from
# interactive builds. Lowering the autogroup's nice as well lets training yield for real.
# The chain runs in a session of its own (re-exec under setsid), so that only it is lowered.
if [[ "$(cat /proc/sys/kernel/sched_autogroup_enabled 2>/dev/null || echo 0)" == 1 ]]; then
  if [[ "$(ps -o sid= -p $$ | tr -d ' ')" != "$$" ]]; then
    exec setsid -w "${BASH_SOURCE[0]}" "$@"
  fi
  echo 19 > /proc/self/autogroup 2>/dev/null || true
fi
cd "$here"
exec "$PYTHON" -m ardup_ref.train.all "$@"
