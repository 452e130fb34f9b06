"""The torch side of a run: device, precision and autocast, torchrun processes, DataLoader options.

Shared by train, eval, viz and the benches; no file I/O. Why here and not in train/: eval and viz
pick a device and a precision too, and must not import the training loop to do it."""

from __future__ import annotations

import os
from contextlib import nullcontext
from dataclasses import dataclass

from laptnet_cli.errors import LaptnetError


# --- devices, precision, processes ----------------------------------------------------------------
@dataclass(frozen=True)
class Dist:
    """This process's place in a (possibly single-process) run."""

    rank: int = 0
    world: int = 1
    local_rank: int = 0

    @property
    def main(self) -> bool:
        return self.rank == 0


def resolve_device(name: str, dist: Dist):
    """``auto`` is CUDA when available; under torchrun each rank takes GPU ``LOCAL_RANK``."""
    import torch

    if name == "auto":
        name = "cuda" if torch.cuda.is_available() else "cpu"
    if name == "cuda":
        if not torch.cuda.is_available():
            raise LaptnetError("--device: cuda was asked for but torch sees no CUDA device")
        torch.cuda.set_device(dist.local_rank)
        return torch.device("cuda", dist.local_rank)
    return torch.device("cpu")


def init_distributed(device_name: str) -> Dist:
    """Join the process group when started by torchrun (WORLD_SIZE > 1); a no-op otherwise."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return Dist()
    import torch
    import torch.distributed as tdist

    dist = Dist(int(os.environ["RANK"]), world, int(os.environ.get("LOCAL_RANK", "0")))
    cuda = device_name == "cuda" or (device_name == "auto" and torch.cuda.is_available())
    if not tdist.is_initialized():
        tdist.init_process_group("nccl" if cuda else "gloo")
    return dist


def cpu_has_fast_bf16(cpuinfo: str = "/proc/cpuinfo") -> bool:
    """Whether this CPU computes bf16 natively (AMX-BF16 or AVX512-BF16, from /proc/cpuinfo).

    Elsewhere torch emulates bf16: a conv step measured 20x slower than fp32 on an AVX2-only AMD
    EPYC, while on an AMX CPU bf16 was 2-5x faster (docs/train.md). Unknown (no /proc/cpuinfo): no.
    """
    try:
        with open(cpuinfo, encoding="utf-8", errors="replace") as f:
            for line in f:
                if line.startswith("flags"):
                    flags = set(line.split(":", 1)[1].split())
                    return bool(flags & {"amx_bf16", "avx512_bf16"})
    except OSError:
        pass
    return False


def resolve_precision(name: str, device) -> str:
    """``auto``: on CPU bf16 where the CPU computes it natively (:func:`cpu_has_fast_bf16`;
    measured ~2-5x faster than fp32 there, see docs/train.md), else fp32; on CUDA bf16 where
    supported, else fp16 (with a gradient scaler)."""
    import torch

    if name == "auto":
        if device.type == "cuda":
            return "bf16" if torch.cuda.is_bf16_supported() else "fp16"
        return "bf16" if cpu_has_fast_bf16() else "fp32"
    if name == "fp16" and device.type != "cuda":
        raise LaptnetError("--precision: fp16 needs CUDA; use bf16 or fp32 on a CPU")
    return name


def autocast(device, precision: str):
    import torch

    if precision == "fp32":
        return nullcontext()
    dtype = torch.bfloat16 if precision == "bf16" else torch.float16
    return torch.autocast(device.type, dtype=dtype)


def default_loader_workers(device) -> int:
    """Loader processes when --workers is not given: 2 on a CPU (measured: loading a sample is ~20 ms
    against a step of seconds, and more workers take cores from the step), and on a GPU every core
    of this job's allocation (at most 8), where loading is what keeps the device busy."""
    from laptnet_cli.runtime import default_workers

    return default_workers() if device.type == "cuda" else min(2, default_workers())


def loader_options(workers: int | None, device) -> dict:
    from functools import partial

    from laptnet_cli.runtime import loader_worker_init, worker_context

    workers = 0 if workers is None else int(workers)
    opts = {"num_workers": workers, "pin_memory": device.type == "cuda"}
    if workers:
        opts.update(prefetch_factor=2, multiprocessing_context=worker_context(), persistent_workers=False,
                    worker_init_fn=partial(loader_worker_init, os.getpid()))
    return opts
