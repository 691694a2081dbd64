"""Time a random-weight sd-vae-ft-mse-shaped AutoencoderKL (python/ardup_ref/vae.py) encoding and
decoding one image on the CPU, the PyTorch side of `ardup-gpu vae bench`.

    python python/scripts/bench_vae.py --size 512 --threads 2
"""

import argparse
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from ardup_ref.vae import AutoencoderKL, VAEConfig  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--size", type=int, default=512)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--runs", type=int, default=1)
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    torch.manual_seed(0)
    cfg = VAEConfig(block_out_channels=[128, 256, 512, 512], layers_per_block=2, norm_num_groups=32)
    vae = AutoencoderKL(cfg).eval()
    x = torch.randn(1, 3, a.size, a.size)
    f = cfg.downsample_factor
    z = torch.randn(1, cfg.latent_channels, a.size // f, a.size // f) * 0.2
    with torch.inference_mode():
        for name, fn, arg in [("encode", vae.encode, x), ("decode", vae.decode, z)]:
            times = []
            for _ in range(a.runs):
                t = time.perf_counter()
                fn(arg)
                times.append(time.perf_counter() - t)
            times.sort()
            print(f"torch {torch.__version__} {a.threads} threads {name} {a.size}x{a.size}: "
                  f"median {times[len(times) // 2]:.2f} s over {a.runs} runs")


if __name__ == "__main__":
    main()
