"""PyTorch CPU timings of the conv shapes `ardup-gpu bench --kernel conv` times, for a same-run
comparison with the WGSL kernels (src/ops/conv.rs, `bench_cases`).

    python python/scripts/bench_conv.py [--threads 2] [--runs 9]

One line per shape: median ms over --runs calls after two warm-up calls, and GFLOP/s
(2 * pixels * Cout * Cin * taps, the count the Rust benchmark uses).
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch
import torch.nn.functional as Fn

# (label, input shape, weight shape, stride, padding); the temporal conv is a (3 x 1) conv over
# [B, C, frames, pixels], the same GEMM the Rust kernel does.
SHAPES = [
    *[(f"3x3 s1 p1 [{n}, {c}, {hw}, {hw}] -> {c}", (n, c, hw, hw), (c, c, 3, 3), 1, 1)
      for n, c, hw in [(1, 32, 64), (1, 64, 16), (6, 64, 16), (6, 32, 16), (6, 64, 8), (6, 128, 16), (6, 128, 64)]],
    ("3x3 s2 asym-pad [1, 128, 64, 64] -> 128", (1, 128, 65, 65), (128, 128, 3, 3), 2, 0),
    ("temporal k3 [1, 6, 128, 32, 32] -> 128", (1, 128, 6, 1024), (128, 128, 3, 1), 1, (1, 0)),
]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--runs", type=int, default=9)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    print(f"torch {torch.__version__}, {args.threads} threads, capability {torch.backends.cpu.get_cpu_capability()}")
    with torch.no_grad():
        for label, xs, ws, stride, pad in SHAPES:
            x, w, b = torch.randn(xs), torch.randn(ws), torch.randn(ws[0])
            y = Fn.conv2d(x, w, b, stride, pad)
            for _ in range(2):
                Fn.conv2d(x, w, b, stride, pad)
            times = []
            for _ in range(args.runs):
                t = time.perf_counter()
                Fn.conv2d(x, w, b, stride, pad)
                times.append(time.perf_counter() - t)
            ms = statistics.median(times) * 1e3
            flops = 2.0 * y[0, 0].numel() * y.shape[0] * ws[0] * ws[1] * ws[2] * ws[3]
            print(f"{label:<44} {ms:9.3f} ms {flops / ms / 1e6:8.1f} GFLOP/s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
