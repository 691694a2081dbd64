#!/usr/bin/env bash
# GPU figures in one short call (issue 23): on a machine with a GPU, the adapter, every kernel
# benchmark with its share of that GPU's f32 peak, a warm plan per stage, and PyTorch CUDA eager
# on the same random-initialised default models as the plan's baseline.
#
#   python/scripts/gpu_check.sh OUT_DIR [ARDUP_GPU_BINARY]
#
# Without a binary it builds one (cargo build --release --locked). Each step writes its own
# file in OUT_DIR and a failed step is reported and skipped, so one missing piece (no CUDA
# PyTorch, say) still leaves the others' figures:
#   info.txt            ardup-gpu info (adapters, limits, features)
#   bench.jsonl         ardup-gpu bench --json: GFLOP/s, GB/s, pct_of_peak per case
#   plan_rust.json      ardup-gpu bench --plan --json on OUT_DIR/plan_w (per-stage medians)
#   plan_torch_cuda.json  bench_plan.py --device cuda on the same files
#   plan_torch_cpu.json   bench_plan.py on the CPU, same files (the CPU row of README Speed)
#   summary.txt         the plan stages side by side
# On a machine whose only adapter is a CPU one it stops after info.txt unless ALLOW_CPU=1
# (for trying the script itself): its figures would not be GPU figures. RUNS (default 5),
# THREADS (PyTorch CPU threads, default all), KERNEL (only benchmark cases whose kernel name
# contains it) and PYTHON (default python3) adjust it.
set -u
out=${1:?usage: gpu_check.sh OUT_DIR [ARDUP_GPU_BINARY]}
bin=${2:-target/release/ardup-gpu}
runs=${RUNS:-5}
threads=${THREADS:-$(nproc)}
py=${PYTHON:-python3}
here=$(cd "$(dirname "$0")" && pwd)
mkdir -p "$out"
failed=()

step() { # name, command...: runs one step, notes a failure and goes on
    local name=$1
    shift
    echo "== $name" >&2
    if ! "$@"; then
        echo "!! $name failed" >&2
        failed+=("$name")
    fi
}

if [ ! -x "$bin" ]; then
    step build cargo build --release --locked --bin ardup-gpu || true
    bin=target/release/ardup-gpu
fi
step info sh -c "'$bin' info > '$out/info.txt' 2>&1"
if grep -qi "no hardware GPU" "$out/info.txt" && [ "${ALLOW_CPU:-0}" != 1 ]; then
    echo "only a CPU adapter here (see $out/info.txt): no GPU figures to take" >&2
    exit 2
fi
step bench sh -c "'$bin' bench --json --runs '$runs' --budget-s 3 ${KERNEL:+--kernel '$KERNEL'} \
    > '$out/bench.jsonl' 2> '$out/bench.err'"
step export "$py" "$here/bench_plan.py" --export "$out/plan_w"
step plan_rust sh -c "'$bin' bench --plan --json --runs '$runs' --weights '$out/plan_w' \
    --image '$out/plan_w/x0.png' > '$out/plan_rust.json' 2> '$out/plan_rust.err'"
step plan_torch_cuda sh -c "'$py' '$here/bench_plan.py' --weights '$out/plan_w' --runs '$runs' \
    --device cuda > '$out/plan_torch_cuda.json'"
step plan_torch_cpu sh -c "'$py' '$here/bench_plan.py' --weights '$out/plan_w' --runs '$runs' \
    --threads '$threads' > '$out/plan_torch_cpu.json'"

"$py" - "$out" > "$out/summary.txt" <<'PY'
import json, sys
from pathlib import Path
out = Path(sys.argv[1])
def read(name):
    try:
        return json.loads((out / name).read_text().strip().splitlines()[-1])
    except (OSError, ValueError, IndexError):
        return None
rust, cuda, cpu = read("plan_rust.json"), read("plan_torch_cuda.json"), read("plan_torch_cpu.json")
print("plan stage medians, ms:", "ardup-gpu on", rust["adapter"] if rust else "-",
      "| PyTorch CUDA eager", (cuda or {}).get("device_name") or "-", "| PyTorch CPU")
for stage in ("encode", "text", "active_region", "planner", "idm", "decode"):
    r = (rust or {}).get("stage_ms", {}).get(stage)
    c = (cuda or {}).get("stage_ms_median", {}).get(stage)
    p = (cpu or {}).get("stage_ms_median", {}).get(stage)
    ratio = f"{r / c:.2f}x CUDA" if r and c else ""
    ms = lambda v: "-" if v is None else f"{v:.1f}"
    print(f"  {stage:<14} {ms(r):>10} {ms(c):>10} {ms(p):>10}  {ratio}")
rows = [json.loads(l) for l in (out / "bench.jsonl").read_text().splitlines() if l.strip()] \
    if (out / "bench.jsonl").exists() else []
pct = sorted(r["pct_of_peak"] for r in rows if r.get("pct_of_peak") is not None)
if pct:
    print(f"kernel cases: {len(rows)}, % of f32 peak median {pct[len(pct) // 2]:.2f}, max {pct[-1]:.2f}")
PY
cat "$out/summary.txt"
if [ ${#failed[@]} -gt 0 ]; then
    echo "failed steps: ${failed[*]}" >&2
    exit 1
fi
