"""Pseudo-label a deterministic subset of a dataset with `ardup-gpu label`, in resumable chunks.

`ardup-gpu label DIR` labels every episode of a folder and writes `<stem>.mask.png` and
`<stem>.active.png` beside it. To label only a subset, each chunk is a folder of symbolic
links to the chosen episodes; a chunk whose masks all exist is skipped, so an interrupted
run resumes at the first unfinished chunk.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time
from pathlib import Path

from .. import data


def chunk_dirs(labels_root: Path) -> list:
    root = Path(labels_root)
    return sorted(p for p in root.glob("chunk_*") if p.is_dir()) if root.is_dir() else []


def _chunk_done(d: Path) -> bool:
    eps = [p for p in d.iterdir() if p.suffix == ".safetensors"]
    return bool(eps) and all(data.pseudo_mask_path(p).exists() for p in eps)


def prepare_chunks(files, labels_root: Path, chunk: int) -> list:
    """Symlink folders chunk_000, chunk_001, ... of `chunk` episodes each."""
    labels_root.mkdir(parents=True, exist_ok=True)
    dirs = []
    for c in range(0, len(files), chunk):
        d = labels_root / f"chunk_{c // chunk:03}"
        d.mkdir(exist_ok=True)
        for f in files[c : c + chunk]:
            link = d / Path(f).name
            if not link.exists():
                os.symlink(Path(f).resolve(), link)
        dirs.append(d)
    return dirs


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m ardup_ref.train.label", description=__doc__)
    ap.add_argument("--data", required=True, type=Path, help="sim collect folder")
    ap.add_argument("--labels", required=True, type=Path, help="output folder of chunk_NNN symlink folders")
    ap.add_argument("--n", type=int, default=2500, help="clips to label")
    ap.add_argument("--chunk", type=int, default=250)
    ap.add_argument("--bin", default=os.environ.get("ARDUP_BIN", "ardup-gpu"), help="ardup-gpu binary")
    args = ap.parse_args(argv)
    # Instance names come from the file names (`{task}-s{seed:06}-p{step:02}`), so the subset
    # is chosen without opening 10k files.
    files = data.episode_files(args.data)
    instances = [f.stem.rsplit("-p", 1)[0] for f in files]
    subset = data.label_subset(files, instances, args.n)
    dirs = prepare_chunks(subset, args.labels, args.chunk)
    for d in dirs:
        if _chunk_done(d):
            continue
        t = time.time()
        print(f"label: {d} ...", flush=True)
        r = subprocess.run([args.bin, "label", str(d)])
        if r.returncode != 0:
            print(f"label: `{args.bin} label {d}` failed with exit code {r.returncode}", file=sys.stderr)
            return r.returncode
        n = sum(1 for p in d.iterdir() if p.suffix == ".safetensors")
        print(f"label: {d.name}: {n} clips in {time.time() - t:.0f} s ({n / (time.time() - t):.2f} clips/s)", flush=True)
    print(f"label: {len(subset)} clips labelled under {args.labels}", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
