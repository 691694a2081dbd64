"""The training loop every model shares: AdamW with warm-up and cosine decay, EMA, gradient
clipping, bf16 autocast, JSONL loss log + loss.png, atomic checkpoints and exact resume.

A model is a `Task`: it builds its network, draws a batch and computes a loss, all from one
`torch.Generator`, so that the generator state in the checkpoint is the whole randomness of
the run and a resumed run repeats an uninterrupted one (bit-exact in fp32).
"""

from __future__ import annotations

import copy
import json
import math
import os
import signal
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import torch

CHECKPOINT = "checkpoint.pt"
LOG = "loss.jsonl"
PLOT = "loss.png"
STOPPED_EXIT = 130  # exit code after a signal-triggered checkpoint, so a driver stops too


@dataclass
class TrainConfig:
    steps: int = 1000
    batch: int = 32
    lr: float = 2e-4
    warmup: int = 500
    min_lr_ratio: float = 0.1  # cosine decay ends at lr * min_lr_ratio
    weight_decay: float = 0.01
    betas: tuple = (0.9, 0.999)
    grad_clip: float = 1.0
    ema_decay: float = 0.999
    # "bf16" (CPU autocast, fp32 master weights), "fp32", or "auto": bf16 where the CPU has
    # AVX-512 (SkylakeX: 1.8-2.7x faster than fp32), fp32 elsewhere (AVX2-only EPYC: bf16
    # autocast ran VAE and planner steps 10-20x slower than fp32; train_bench.py).
    precision: str = "auto"
    checkpoint_every: int = 500
    log_every: int = 25
    seed: int = 0
    # 0 = auto: start at 1 and re-measure 1 against 2 every `probe_every` steps. On this
    # shared 2-core machine at nice 19, 2 threads ran a VAE step 5x slower than 1 while
    # other jobs held the cores (the threads wait on each other), and 1.75x faster when idle.
    threads: int = 0
    probe_every: int = 200
    # "auto" (cuda if available, else mps, else cpu), or a torch device name ("cuda:1").
    # Randomness and data stay on the CPU (one generator), so a run draws the same batches on
    # every device, and checkpoints move between devices.
    device: str = "auto"
    extra: dict = field(default_factory=dict)  # model-specific settings

    def to_dict(self) -> dict:
        d = asdict(self)
        d["betas"] = list(self.betas)
        return d


def resolve_device(device: str) -> torch.device:
    """"auto" -> the first of cuda, mps, cpu that this PyTorch can use; else the name given."""
    if device == "auto":
        if torch.cuda.is_available():
            return torch.device("cuda")
        mps = getattr(torch.backends, "mps", None)
        if mps is not None and mps.is_available():
            return torch.device("mps")
        return torch.device("cpu")
    try:
        dev = torch.device(device)
    except RuntimeError as e:
        raise ValueError(f"device {device!r}: {e}") from None
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"device {device!r}: this PyTorch sees no CUDA device")
    return dev


def resolve_precision(precision: str, device: torch.device | None = None) -> str:
    """"auto" -> on a CPU, "bf16" where PyTorch's kernels use AVX-512 (or better), else "fp32";
    on CUDA, "bf16" where the GPU supports it (Ampere and newer), else "fp32"."""
    if precision != "auto":
        return precision
    if device is not None and device.type == "cuda":
        return "bf16" if torch.cuda.is_bf16_supported() else "fp32"
    if device is not None and device.type != "cpu":
        return "fp32"
    capability = torch.backends.cpu.get_cpu_capability()
    return "bf16" if capability.startswith(("AVX512", "AMX")) else "fp32"


def to_device(batch, device: torch.device):
    """A batch (a tensor, or tuples/lists of them) on `device`; the CPU needs no copy."""
    if device.type == "cpu":
        return batch
    if isinstance(batch, torch.Tensor):
        return batch.to(device, non_blocking=True)
    if isinstance(batch, (tuple, list)):
        return type(batch)(to_device(b, device) for b in batch)
    return batch


def lr_at(cfg: TrainConfig, step: int) -> float:
    """Linear warm-up, then cosine decay to lr * min_lr_ratio at the last step."""
    if step < cfg.warmup:
        return cfg.lr * (step + 1) / cfg.warmup
    span = max(1, cfg.steps - cfg.warmup)
    p = min(1.0, (step - cfg.warmup) / span)
    return cfg.lr * (cfg.min_lr_ratio + (1 - cfg.min_lr_ratio) * 0.5 * (1 + math.cos(math.pi * p)))


class EMA:
    """Exponential moving average of parameters and buffers; warm-up decay min(d, (1+n)/(10+n))."""

    def __init__(self, model: torch.nn.Module, decay: float):
        self.decay = decay
        self.model = copy.deepcopy(model).eval()
        for p in self.model.parameters():
            p.requires_grad_(False)

    @torch.no_grad()
    def update(self, model: torch.nn.Module, step: int) -> None:
        d = min(self.decay, (1 + step) / (10 + step))
        for e, p in zip(self.model.parameters(), model.parameters()):
            if p.requires_grad:
                e.mul_(d).add_(p.detach(), alpha=1 - d)
            else:
                # Frozen: e * d + e * (1 - d) is not e in floating point; keep it exact.
                e.copy_(p.detach())
        for e, b in zip(self.model.buffers(), model.buffers()):
            e.copy_(b)


class Task:
    """One trainable model. Subclasses set `name` and implement the three methods. `batch`
    draws everything random from `gen` and gathers its tensors on the CPU; the trainer moves
    them to the training device, so `loss` must use only the batch and the model."""

    name = "task"

    def build(self) -> torch.nn.Module:
        raise NotImplementedError

    def batch(self, gen: torch.Generator, size: int):
        raise NotImplementedError

    def loss(self, model: torch.nn.Module, batch, gen: torch.Generator) -> torch.Tensor:
        raise NotImplementedError

    def summary(self) -> dict:
        """Facts about the data for the run's config.json."""
        return {}


def atomic_torch_save(obj, path: Path) -> None:
    tmp = path.with_name(path.name + ".tmp")
    torch.save(obj, tmp)
    os.replace(tmp, path)


def atomic_write_text(path: Path, text: str) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


class RunLock:
    """An exclusive lock on a folder (flock on FOLDER/.lock), so that two processes never train
    into the same run (a second `train_all.sh` while the first still runs, for instance)."""

    def __init__(self, folder: Path):
        self.path = Path(folder) / ".lock"
        self.fd = None

    def acquire(self) -> "RunLock":
        import fcntl

        self.path.parent.mkdir(parents=True, exist_ok=True)
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.read(fd, 64).decode(errors="replace").strip() or "?"
            os.close(fd)
            raise ValueError(f"{self.path.parent}: another process (pid {holder}) is using this run folder") from None
        os.ftruncate(fd, 0)
        os.write(fd, str(os.getpid()).encode())
        self.fd = fd
        return self

    def release(self) -> None:
        if self.fd is not None:
            os.close(self.fd)
            self.fd = None

    def __del__(self):
        self.release()


class StopFlag:
    """SIGTERM/SIGINT set a flag; the loop checkpoints at the end of the current step."""

    def __init__(self):
        self.signal = None
        self._old = {}

    def __enter__(self):
        for s in (signal.SIGTERM, signal.SIGINT):
            self._old[s] = signal.signal(s, self._set)
        return self

    def _set(self, signum, _frame):
        self.signal = signum

    def __exit__(self, *exc):
        for s, h in self._old.items():
            signal.signal(s, h)


def read_log(run: Path) -> list:
    p = Path(run) / LOG
    if not p.exists():
        return []
    return [json.loads(line) for line in p.read_text().splitlines() if line.strip()]


def _truncate_log(run: Path, step: int) -> None:
    """Drop log lines past the checkpoint's step, so that a resumed run does not repeat them."""
    rows = [r for r in read_log(run) if r["step"] <= step]
    atomic_write_text(Path(run) / LOG, "".join(json.dumps(r) + "\n" for r in rows))


def plot_losses(run: Path) -> None:
    rows = read_log(run)
    if not rows:
        return
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4))
    keys = sorted({k for r in rows for k in r if k.startswith("loss")})
    for k in keys:
        pts = [(r["step"], r[k]) for r in rows if k in r]
        ax.plot([p[0] for p in pts], [p[1] for p in pts], label=k)
    ax.set_xlabel("step")
    ax.set_yscale("log")
    ax.set_title(Path(run).name)
    ax.legend()
    ax.grid(alpha=0.3)
    tmp = Path(run) / (PLOT + ".tmp.png")
    fig.savefig(tmp, dpi=90)
    plt.close(fig)
    os.replace(tmp, Path(run) / PLOT)


class ThreadTuner:
    """Picks torch's thread count (1 or 2) by the median wall time of short probe windows."""

    WINDOW = 10

    def __init__(self, threads: int, probe_every: int, quiet: bool):
        self.auto = threads == 0
        self.current = 1 if self.auto else threads
        self.probe_every, self.quiet = probe_every, quiet
        self.next_probe = self.WINDOW
        self.recent, self.probe, self.base = [], None, None
        torch.set_num_threads(self.current)

    def after_step(self, step: int, seconds: float) -> None:
        if not self.auto:
            return
        if self.probe is not None:
            self.probe.append(seconds)
            # One step at twice the baseline ends the probe early: no need to lose ten.
            if len(self.probe) == self.WINDOW or seconds > 2 * self.base:
                alt = sorted(self.probe)[len(self.probe) // 2]
                keep = alt < self.base and len(self.probe) == self.WINDOW
                if not self.quiet:
                    print(f"threads: {self.current} -> {alt:.3f} s/step against {self.base:.3f}: "
                          f"{'keeping' if keep else 'back to'} {self.current if keep else 3 - self.current}", flush=True)
                if not keep:
                    self.current = 3 - self.current
                    torch.set_num_threads(self.current)
                self.probe, self.recent = None, []
                self.next_probe = step + self.probe_every
            return
        self.recent = (self.recent + [seconds])[-self.WINDOW :]
        if step >= self.next_probe and len(self.recent) == self.WINDOW:
            self.base = sorted(self.recent)[self.WINDOW // 2]
            self.current = 3 - self.current
            torch.set_num_threads(self.current)
            self.probe = []


class Trainer:
    """Trains `task` into the folder `run`, as one process or as one rank of a torchrun job
    (`distributed.DataParallel`: rank 0 writes, every rank computes its share of each batch)."""

    def __init__(self, task: Task, cfg: TrainConfig, run: Path, quiet: bool = False, parallel=None):
        from .distributed import DataParallel

        self.task, self.cfg, self.run = task, cfg, Path(run)
        self.device = resolve_device(cfg.device)
        if self.device.type == "cuda" and "LOCAL_RANK" in os.environ:
            self.device = torch.device("cuda", int(os.environ["LOCAL_RANK"]))
        self.dp = parallel if parallel is not None else DataParallel.from_env(self.device)
        self.quiet = quiet or not self.dp.is_main
        self.run.mkdir(parents=True, exist_ok=True)
        # Held for the life of the trainer (released by the OS when the process ends); by rank
        # 0 only, so two jobs never train into one run but the ranks of one job share it.
        self.lock = RunLock(self.run).acquire() if self.dp.is_main else None
        torch.manual_seed(cfg.seed)
        self.model = task.build().to(self.device)
        self.ema = EMA(self.model, cfg.ema_decay)
        self.opt = torch.optim.AdamW(
            self.model.parameters(), lr=cfg.lr, betas=tuple(cfg.betas), weight_decay=cfg.weight_decay
        )
        self.gen = torch.Generator().manual_seed(cfg.seed)
        self.step = 0
        if (self.run / CHECKPOINT).exists():
            self._load()
        elif self.dp.is_main:
            _truncate_log(self.run, -1)
        if self.dp.is_main:
            summary = {"model": task.name, "train": cfg.to_dict(), "data": task.summary()}
            if self.dp.enabled:
                summary["ranks"] = self.dp.world
            atomic_write_text(self.run / "config.json", json.dumps(summary, indent=2, sort_keys=True))
        # No rank reads the checkpoint while rank 0 may still be replacing it.
        self.dp.barrier()

    @property
    def is_main(self) -> bool:
        """Whether this process writes the run's files and evaluates at the end (rank 0)."""
        return self.dp.is_main

    # -- checkpoints ---------------------------------------------------------
    def state(self) -> dict:
        return {
            "step": self.step,
            "model": self.model.state_dict(),
            "ema": self.ema.model.state_dict(),
            "opt": self.opt.state_dict(),
            "gen": self.gen.get_state(),
            "torch_rng": torch.get_rng_state(),
            "train": self.cfg.to_dict(),
            "task": self.task.name,
        }

    def save(self) -> None:
        if self.dp.is_main:
            atomic_torch_save(self.state(), self.run / CHECKPOINT)

    def final_model(self) -> torch.nn.Module:
        """The EMA weights on the CPU in eval mode: what is evaluated and exported."""
        return copy.deepcopy(self.ema.model).cpu().eval()

    def _load(self) -> None:
        path = self.run / CHECKPOINT
        # Onto the CPU, then copied into the parameters wherever they live: checkpoints move
        # between CPU and GPU machines (AdamW moves its state to its parameters' device).
        ck = torch.load(path, map_location="cpu", weights_only=False)
        if ck.get("task") != self.task.name:
            raise ValueError(f"{path}: checkpoint is for model {ck.get('task')!r}, not {self.task.name!r}")
        self.model.load_state_dict(ck["model"])
        self.ema.model.load_state_dict(ck["ema"])
        self.opt.load_state_dict(ck["opt"])
        self.gen.set_state(ck["gen"])
        torch.set_rng_state(ck["torch_rng"])
        self.step = int(ck["step"])
        if self.dp.is_main:
            _truncate_log(self.run, self.step)
        if not self.quiet:
            print(f"{self.task.name}: resumed at step {self.step} from {path}", flush=True)

    # -- loop ----------------------------------------------------------------
    def _autocast(self):
        precision = resolve_precision(self.cfg.precision, self.device)
        kind = self.device.type if self.device.type in ("cpu", "cuda") else "cpu"
        if precision == "bf16":
            return torch.autocast(kind, dtype=torch.bfloat16)
        if precision == "fp32":
            return torch.autocast(kind, enabled=False)
        raise ValueError(f"precision must be auto, bf16 or fp32, got {self.cfg.precision!r}")

    def train_step(self) -> float:
        for g in self.opt.param_groups:
            g["lr"] = lr_at(self.cfg, self.step)
        self.model.train()
        # Every rank draws the whole batch (same generator, same draws) and keeps its share.
        batch, weight = self.dp.shard(self.task.batch(self.gen, self.cfg.batch))
        batch = to_device(batch, self.device)
        with self._autocast():
            loss = self.task.loss(self.model, batch, self.gen) * weight
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        self.dp.average_gradients(self.model.parameters())
        if self.cfg.grad_clip > 0:
            torch.nn.utils.clip_grad_norm_(self.model.parameters(), self.cfg.grad_clip)
        self.opt.step()
        self.ema.update(self.model, self.step)
        self.step += 1
        return self.dp.mean(float(loss.detach()))

    def fit(self, steps: int | None = None) -> int:
        """Train to `steps` (default cfg.steps). Returns 0, or STOPPED_EXIT after a signal."""
        end = self.cfg.steps if steps is None else steps
        log = open(self.run / LOG, "a") if self.dp.is_main else None
        window, t_window, t0 = [], time.time(), time.time()
        code = 0
        # On a GPU the CPU only gathers batches: no thread probing.
        on_cpu = self.device.type == "cpu"
        threads = self.cfg.threads if on_cpu else (self.cfg.threads or torch.get_num_threads())
        if self.dp.enabled and threads == 0:
            # Ranks probing thread counts on their own would slow each other's probes.
            threads = max(1, (os.cpu_count() or 1) // self.dp.world)
        tuner = ThreadTuner(threads, self.cfg.probe_every, self.quiet)
        if not self.quiet:
            where = f"CPU {torch.backends.cpu.get_cpu_capability()}" if on_cpu else str(self.device)
            print(f"{self.task.name}: precision {resolve_precision(self.cfg.precision, self.device)} "
                  f"({where})", flush=True)
        with StopFlag() as stop:
            while self.step < end:
                ts = time.time()
                window.append(self.train_step())
                tuner.after_step(self.step, time.time() - ts)
                if self.step % self.cfg.log_every == 0 or self.step == end:
                    dt = (time.time() - t_window) / len(window)
                    row = {"step": self.step, "loss": sum(window) / len(window), "lr": lr_at(self.cfg, self.step - 1), "s_per_step": dt, "threads": tuner.current}
                    if log is not None:
                        log.write(json.dumps(row) + "\n")
                        log.flush()
                    if not self.quiet:
                        eta = (end - self.step) * dt / 3600
                        print(f"{self.task.name} step {self.step}/{end} loss {row['loss']:.5f} {dt:.3f} s/step ({tuner.current} threads) eta {eta:.2f} h", flush=True)
                    window, t_window = [], time.time()
                if self.step % self.cfg.checkpoint_every == 0 or self.step == end:
                    self.save()
                    if self.dp.is_main:
                        plot_losses(self.run)
                if self.dp.any(stop.signal is not None):
                    self.save()
                    if self.dp.is_main:
                        plot_losses(self.run)
                    if not self.quiet:
                        print(f"{self.task.name}: signal {stop.signal}: checkpoint at step {self.step}", flush=True)
                    code = STOPPED_EXIT
                    break
        if log is not None:
            log.close()
        self.dp.barrier()
        if not self.quiet and code == 0:
            print(f"{self.task.name}: done, {self.step} steps in this process {time.time() - t0:.0f} s", flush=True)
        return code
