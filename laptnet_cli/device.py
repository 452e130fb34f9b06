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


def parse_device_name(name: str) -> tuple[str, int | None]:
    """``auto``, ``cpu``, ``cuda`` or ``cuda:N`` -> (kind, index or None); LaptnetError otherwise.
    For option checks (``--device``) as well as :func:`resolve_device`."""
    text = str(name).strip().lower()
    if text in ("auto", "cpu", "cuda"):
        return text, None
    kind, _, index = text.partition(":")
    if kind == "cuda" and index.isdigit():
        return "cuda", int(index)
    raise LaptnetError(f"--device: '{name}' is not auto, cpu, cuda or cuda:N")


def resolve_device(name: str, dist: Dist):
    """``auto`` is CUDA when available; ``cuda`` is GPU 0, or under torchrun GPU ``LOCAL_RANK`` of
    each rank; ``cuda:N`` is GPU N (one process only: under torchrun each rank takes its own)."""
    import torch

    kind, index = parse_device_name(name)
    if kind == "auto":
        kind = "cuda" if torch.cuda.is_available() else "cpu"
    if kind == "cpu":
        return torch.device("cpu")
    if not torch.cuda.is_available():
        raise LaptnetError(f"--device: {name} was asked for but torch sees no CUDA device")
    if index is None:
        index = dist.local_rank
    elif dist.world > 1:
        raise LaptnetError(f"--device {name}: under torchrun each rank takes GPU LOCAL_RANK; give --device cuda "
                           "(and CUDA_VISIBLE_DEVICES to choose the GPUs)")
    elif index >= torch.cuda.device_count():
        raise LaptnetError(f"--device {name}: torch sees {torch.cuda.device_count()} CUDA device(s), "
                           f"0 to {torch.cuda.device_count() - 1}")
    torch.cuda.set_device(index)
    return torch.device("cuda", index)


def init_distributed(device_name: str) -> Dist:
    """Join the process group when started by torchrun (WORLD_SIZE > 1); a no-op otherwise."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return Dist()
    import torch
    import torch.distributed as tdist

    dist = Dist(int(os.environ["RANK"]), world, int(os.environ.get("LOCAL_RANK", "0")))
    kind, _ = parse_device_name(device_name)
    cuda = kind == "cuda" or (kind == "auto" and torch.cuda.is_available())
    if not tdist.is_initialized():
        tdist.init_process_group("nccl" if cuda else "gloo")
    return dist


def cpu_has_fast_bf16(cpuinfo: str = "/proc/cpuinfo") -> bool:
    """Whether this CPU computes bf16 natively (AMX-BF16 or AVX512-BF16, from /proc/cpuinfo).

    Elsewhere torch emulates bf16, far slower than fp32 (docs/train.md, "Why the device defaults").
    Unknown (no /proc/cpuinfo): no.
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
    """``auto``: on CPU bf16 where the CPU computes it natively (:func:`cpu_has_fast_bf16`: faster than
    fp32 there, docs/train.md), else fp32; on CUDA bf16 where supported, else fp16 (with a gradient
    scaler)."""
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


# --- per-CPU speed defaults (issue 24; the figures behind them: docs/train.md, "Why the device defaults") --
def available_cores() -> int:
    """Physical cores this process may run on: the CPUs of its affinity (a cluster job's allocation,
    not the whole node) counted once per core (hyperthread siblings share one); at least 1."""
    try:
        cpus = sorted(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return max(1, os.cpu_count() or 1)
    cores = set()
    for cpu in cpus:
        try:
            with open(f"/sys/devices/system/cpu/cpu{cpu}/topology/thread_siblings_list", encoding="ascii") as f:
                cores.add(f.read().strip())
        except OSError:
            cores.add(str(cpu))
    return max(1, len(cores))


def set_threads(n: int | None = None) -> int:
    """Intra-op threads of this process's torch ops (and cv2's, in the training process), ``n``
    or :func:`available_cores`; returns the number set. More threads than free cores never pays:
    two OpenMP threads sharing a core with a third busy thread (a loader worker, another job) wait
    for each other at every op (docs/train.md, "Why the device defaults")."""
    import torch

    n = available_cores() if n is None else int(n)
    if n < 1:
        raise LaptnetError(f"--threads: must be a whole number >= 1, got {n}")
    if torch.get_num_threads() != n:
        torch.set_num_threads(n)
    try:
        import cv2

        cv2.setNumThreads(n)
    except ImportError:  # pragma: no cover - cv2 is a dependency
        pass
    return n


def channels_last_pays(device, precision: str) -> bool:
    """Whether the model and images go channels_last. Yes on CUDA and wherever bf16 is native on
    the CPU (oneDNN's bf16 kernels want it); no in fp32 on a CPU without native bf16, where NCHW
    was the faster layout (docs/train.md, "Why the device defaults")."""
    if device.type != "cpu":
        return True
    return precision == "bf16" or cpu_has_fast_bf16()


def adam_options(device) -> dict:
    """Keyword options of ``torch.optim.Adam`` for parameters on ``device``: the fused kernel (one op
    per step for all tensors; torch's default on a CPU is one op per tensor and update term, ~12
    per tensor, which two OpenMP threads pay a wait for each). Same update up to float rounding
    (last-bit differences of the fp32 sums)."""
    return {"fused": True} if device.type in ("cpu", "cuda") else {}


def default_loader_workers(device) -> int:
    """Loader processes when --workers is not given. On a GPU every core of this job's allocation
    (at most 8), where loading is what keeps the device busy. On a CPU a worker gets a core of its
    own, taken from the step's threads (:func:`step_threads`): none up to 4 cores (the batch is
    read between steps), then one per 8 cores, at most 2. A worker that shares a core with the
    step's OpenMP threads makes every op of the step wait for it, the more the larger its share of
    the step (the figures: docs/train.md, "Speed on CPUs without bf16"). Where bf16 is native (AMX,
    AVX512-BF16) the defaults measured there are kept: up to 2 workers beside torch's default threads."""
    from laptnet_cli.runtime import default_workers

    if device.type == "cuda":
        return default_workers()
    if cpu_has_fast_bf16():  # as measured there before issue 24 (docs/train.md, "Measured"): kept
        return min(2, default_workers())
    cores = available_cores()
    return 0 if cores <= 4 else min(2, max(1, cores // 8))


def step_threads(device, workers: int) -> int:
    """Intra-op threads of the training and evaluation steps: on a CPU the cores that its loader
    workers leave (at least 1); elsewhere every core (they only feed the GPU)."""
    cores = available_cores()
    return max(1, cores - int(workers or 0)) if device.type == "cpu" else cores


def threads_for_step(device, workers: int, threads: int | None = None) -> int:
    """Set the intra-op threads of a training or evaluation run and return them: ``threads`` when
    given (a --threads option); else at most :func:`step_threads` (fewer where the process was set
    to fewer before: a caller's, or the test suite's, ``torch.set_num_threads`` is kept)."""
    import torch

    if threads is not None:
        return set_threads(threads)
    if device.type == "cpu" and cpu_has_fast_bf16():  # kept as measured there (default_loader_workers)
        return torch.get_num_threads()
    limit = step_threads(device, workers)
    return set_threads(limit) if torch.get_num_threads() > limit else torch.get_num_threads()


#: Freed heap memory a CPU training or evaluation process keeps for its next step: up to 1 GiB (the
#: sharded stages keep 128 MiB, laptnet_cli.runtime.TRIM_THRESHOLD; glibc's default is 128 KiB, rising
#: to 64 MiB as large blocks are freed).
STEP_KEEP_BYTES = 1 << 30


def keep_step_memory(device) -> bool:
    """On a CPU run, keep the memory a step frees for the next step's tensors
    (:func:`laptnet_cli.runtime.keep_freed_memory` with :data:`STEP_KEEP_BYTES`: blocks up to 32 MiB
    from the heap, freed heap not handed back to the system). Returns whether it was set (False on
    CUDA, where a step's tensors are not in host memory, and where the C library has no mallopt).

    Why: torch's CPU allocator asks malloc for every tensor; under glibc's adaptive defaults a
    training step handed tens of MB back to the system when its activations were freed and faulted
    them in again (zero-filled pages) in the next: 30,800 page faults a step at the demo size, 5 %
    of its time (docs/train.md, "Speed on CPUs without bf16"). The process keeps its peak heap
    instead, which the next step needs again anyway. Values are unchanged: this is where memory
    comes from, not what is computed. Process-wide, until the process ends."""
    if device.type != "cpu":
        return False
    from laptnet_cli.runtime import keep_freed_memory

    return keep_freed_memory(STEP_KEEP_BYTES)


def loader_options(workers: int | None, device) -> dict:
    from functools import partial

    from laptnet_cli.runtime import loader_worker_init, worker_context

    workers = 0 if workers is None else int(workers)
    opts = {"num_workers": workers, "pin_memory": device.type == "cuda"}
    if workers:
        opts.update(prefetch_factor=2, multiprocessing_context=worker_context(), persistent_workers=False,
                    worker_init_fn=partial(loader_worker_init, os.getpid()))
    return opts
