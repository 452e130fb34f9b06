"""``laptnet train``: fit LAPTNet (or the LSS baseline) on GT and depth shards, validate, checkpoint.

Shape of a run folder::

    RUN/config.json      the resolved TrainConfig and the inputs (written at the start)
    RUN/metrics.jsonl    one line per validation: step, epoch, loss, IoU per class, samples/s
    RUN/last.pt          the latest checkpoint (spec §7), written atomically
    RUN/best.pt          the checkpoint of the best mean validation IoU so far
    RUN/skipped.jsonl    only with --on-error skip and a sample that failed to load: one line per skip
    RUN/.laptnet/lock    held (flock) by the run writing the folder

At each checkpoint best.pt is written first, then last.pt, then the metrics line: a run killed
anywhere resumes from a last.pt whose best.pt and metrics are at least as new, and the metrics
line a kill cut off is restored from the checkpoint, which carries it.

Determinism: the model is initialised from ``--seed``, the data order of every epoch and every
augmentation draw are functions of (seed, epoch, position), and the checkpoint holds the step,
the optimiser and the RNG state, so on CPU a run stopped and resumed reaches the same weights as
one that never stopped. Under ``torchrun`` the same command runs DistributedDataParallel (gloo on
CPU, NCCL on CUDA); rank 0 writes the run folder.
"""

from __future__ import annotations

import json
import os
import time
from contextlib import contextmanager, nullcontext
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from laptnet_cli.errors import LaptnetError
from laptnet_cli.train.config import RESUMABLE_CHANGES, TrainConfig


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


def to_device(batch: dict, device, channels_last: bool) -> dict:
    """Move a collated batch; images become normalised float32 (B, N, 3, fH, fW) on the device."""
    import torch

    from laptnet_cli.train.batches import normalise_images

    non_blocking = device.type == "cuda"
    out = {k: v.to(device, non_blocking=non_blocking) for k, v in batch.items()}
    images = normalise_images(out["images"])  # (B, N, 3, fH, fW) float32
    if channels_last:
        b, n = images.shape[:2]
        images = images.flatten(0, 1).contiguous(memory_format=torch.channels_last).unflatten(0, (b, n))
    out["images"] = images
    return out


# --- inputs -----------------------------------------------------------------------------------------
@dataclass
class Inputs:
    """The opened and cross-checked inputs of a run."""

    dataset: object
    gt: object
    depth: object
    preprocessing: object
    train_tokens: list
    val_tokens: list
    shard_of: list
    skipped: list  # [{"sample_token", "reason", "split"}]: samples left out before training (--on-error skip)


def open_inputs(dataroot, version, gt_dir, depth_dir, cfg: TrainConfig, console=None, progress=False) -> Inputs:
    """Open GT and depth (checksums verified), check they agree with each other, the config and
    the images; select the train and validation samples."""
    from laptnet_cli.conventions import CAMERA_CHANNELS
    from laptnet_cli.depth.format import DepthMaps
    from laptnet_cli.frames import check_image_size
    from laptnet_cli.gt.format import GroundTruth
    from laptnet_cli.runtime import load_dataset

    gt = GroundTruth.open(gt_dir)
    depth = DepthMaps.open(depth_dir)
    gt_where, depth_where = Path(gt_dir) / "manifest.json", Path(depth_dir) / "manifest.json"
    missing = [c for c in cfg.classes if c not in gt.classes]
    if missing:
        raise LaptnetError(f"--class: {', '.join(missing)} not in {gt_where} (it has {', '.join(gt.classes)})")
    have = [int(d) for d in depth.manifest["downsample"]]
    lacking = [d for d in cfg.downsample if d not in have]
    if lacking:
        raise LaptnetError(
            f"--downsample: {', '.join(map(str, lacking))} not in {depth_where} (it has {', '.join(map(str, have))})"
        )
    check_same_dataset(gt, depth)
    gt_version = gt.manifest.get("dataset", {}).get("version")
    if gt_version != version:
        raise LaptnetError(f"--version: '{version}' but {gt_where} was made from '{gt_version}'")

    dataset = load_dataset(dataroot, version, console, progress and console is not None)
    preprocessing = depth.preprocessing
    skipped = []

    gt_tokens = set(gt.tokens)

    def tokens_of(split: str, role: str, option: str) -> list:
        known = dataset.split_names
        if split not in known:  # named by its own option: --split or --val-split
            raise LaptnetError(f"{option}: unknown split '{split}' for {version} (known: {', '.join(sorted(known))})")
        samples = dataset.samples([split])
        tokens = [s.token for s in samples]
        absent_gt = [t for t in tokens if t not in gt_tokens]
        if absent_gt:
            raise LaptnetError(
                f"{gt_where}: no ground truth for {len(absent_gt)} of the {len(tokens)} {role} samples (split "
                f"'{split}'), e.g. {absent_gt[0]}; run gen-gt with that split"
            )
        kept, left_out = samples_with_depth(depth, tokens, cfg.on_error, f"{role} samples (split '{split}')")
        skipped.extend({**entry, "split": split} for entry in left_out)
        return kept

    train_tokens = tokens_of(cfg.split, "training", "--split")
    if not train_tokens:
        raise LaptnetError(f"--split: split '{cfg.split}' of {version} holds no samples")
    if cfg.batch_size > len(train_tokens):  # one step would repeat samples within its batch
        raise LaptnetError(f"--batch-size: {cfg.batch_size} is larger than the {len(train_tokens)} training samples "
                           f"of split '{cfg.split}'; give at most {len(train_tokens)}")
    val_tokens = tokens_of(cfg.val_split, "validation", "--val-split") if cfg.val_split else []
    for token in train_tokens + val_tokens:  # every camera the loader will read, before the first step
        sample = dataset.sample(token)
        for channel in CAMERA_CHANNELS:
            check_image_size(dataset.channel_data(token, channel), sample, preprocessing.image_size)

    # Shard of each training sample in the GT folder: samples are visited shard by shard.
    position = {t: i for i, t in enumerate(gt.tokens)}
    bounds = np.cumsum([int(s["rows"]) for s in gt.manifest["shards"]])
    shard_of = [int(np.searchsorted(bounds, position[t], side="right")) for t in train_tokens]
    return Inputs(dataset, gt, depth, preprocessing, train_tokens, val_tokens, shard_of, skipped)


def check_same_dataset(gt, depth) -> None:
    """GT and depth folders must come from one dataset (the same folder and version): maps of one
    dataset paired with the ground truth of another would train on nonsense without any error."""
    gt_where, depth_where = gt.out / "manifest.json", depth.out / "manifest.json"
    gt_set, depth_set = gt.manifest.get("dataset") or {}, depth.manifest.get("dataset") or {}
    if gt_set.get("version") != depth_set.get("version"):
        raise LaptnetError(f"{gt_where} is of dataset version '{gt_set.get('version')}' but {depth_where} of "
                           f"'{depth_set.get('version')}'")
    if gt_set.get("dataroot") != depth_set.get("dataroot"):
        raise LaptnetError(f"{gt_where} was made from the dataset {gt_set.get('dataroot')} but {depth_where} from "
                           f"{depth_set.get('dataroot')}; make both from one dataset")


def samples_with_depth(depth, tokens, on_error: str, what: str) -> tuple[list, list]:
    """``tokens`` that the depth folder has maps for, and the ``[{"sample_token", "reason"}]`` of those
    it lacks because precompute-depth skipped them (``--on-error skip`` there). With ``on_error``
    "stop" any missing sample is an error; with "skip" only a sample the depth folder never had is."""
    known = set(depth.sample_tokens())
    absent = [t for t in tokens if t not in known]
    if not absent:
        return list(tokens), []
    where = depth.out / "manifest.json"
    reasons = {e.get("sample_token"): e.get("reason", "") for e in depth.manifest.get("skipped") or []
               if isinstance(e, dict)}
    never = [t for t in absent if t not in reasons]
    if never:
        raise LaptnetError(f"{where}: no depth maps for {len(never)} of the {len(tokens)} {what}, e.g. {never[0]}; "
                           "run precompute-depth with that split")
    if on_error != "skip":
        raise LaptnetError(
            f"{where}: no depth maps for {len(absent)} of the {len(tokens)} {what}: precompute-depth skipped them "
            f"(e.g. {absent[0]}: {reasons[absent[0]]}); pass --on-error skip to go on without them"
        )
    left_out = [{"sample_token": t, "reason": f"no depth maps (skipped by precompute-depth: {reasons[t]})"}
                for t in absent]
    return [t for t in tokens if t in known], left_out


# --- the model --------------------------------------------------------------------------------------
def model_config(cfg: TrainConfig, grid, n_classes: int):
    from laptnet_cli.model import ModelConfig, ModelError

    try:
        return ModelConfig(
            model=cfg.model,
            encoder=cfg.encoder,
            channels=cfg.channels,
            factors=tuple(cfg.downsample),
            encoder_base_width=cfg.encoder_width,
            decoder_width=cfg.decoder_width,
            n_classes=n_classes,
            xbound=tuple(grid.xbound),
            ybound=tuple(grid.ybound),
            zbound=tuple(cfg.zbound),
        )
    except ModelError as exc:
        raise LaptnetError(f"model: {exc}") from None


def forward(model, batch: dict, factors) -> torch.Tensor:  # noqa: F821
    """logits (B, n, H, W) of a device batch."""
    depth = {d: batch[f"depth_{d}"] for d in factors}  # {d: (B, N, fH/d, fW/d)}
    return model(batch["images"], depth, batch["inv_intrinsics"], batch["grid_from_cam"])


def evaluate_iou(model, loader, device, precision: str, factors, classes, dist: Dist, channels_last: bool,
                 skipped: list | None = None):
    """IoUAccumulator over a loader of EvalSamples (each rank its share, summed across ranks).
    Samples the loader skipped (``--on-error skip``) are appended to ``skipped``."""
    import torch

    from laptnet_cli.train.batches import batch_problems
    from laptnet_cli.train.metrics import IoUAccumulator

    acc = IoUAccumulator(classes)
    was_training = model.training
    model.eval()
    with torch.no_grad():
        for batch in loader:
            problems = batch_problems(batch)
            if skipped is not None:
                skipped.extend(problems)
            if "target" not in batch:
                continue
            batch.pop("index", None)
            batch = to_device(batch, device, channels_last)
            with autocast(device, precision):
                logits = forward(model, batch, factors)
            acc.update(logits.float(), batch["target"])
    model.train(was_training)
    if dist.world > 1:
        import torch.distributed as tdist

        counts = torch.tensor(np.concatenate([acc.intersection, acc.union, [acc.samples]]), dtype=torch.int64)
        tdist.all_reduce(counts)
        n = len(classes)
        merged = IoUAccumulator(classes)
        merged.add_counts(counts[:n].numpy(), counts[n : 2 * n].numpy(), int(counts[-1]))
        return merged
    return acc


# --- the run ----------------------------------------------------------------------------------------
def train(
    dataroot,
    version: str,
    gt_dir,
    depth_dir,
    out,
    flags: dict,
    config_file=None,
    resume: bool = False,
    overwrite: bool = False,
    progress: bool = True,
    console=None,
) -> dict:
    """Run (or resume) training; returns a summary dict. ``flags`` are the explicitly given options."""
    import torch

    from laptnet_cli.outputs import check_output_folder
    from laptnet_cli.train.config import build_config

    cfg = build_config(flags, config_file)
    inputs = (("--dataroot", dataroot), ("--gt", gt_dir), ("--depth", depth_dir), ("--pretrained", cfg.pretrained))
    out = check_output_folder(out, RUN_KIND, "--out", inputs, overwrite, command="train")
    ckpt = None
    last = out / "last.pt"
    started_over = False
    if resume and not last.exists() and (out / "config.json").exists():
        started_over = True  # killed before its first checkpoint: nothing to keep, start again
    elif resume:
        from laptnet_cli.train.checkpoint import load_checkpoint

        if not last.exists():
            raise LaptnetError(f"{last}: nothing to resume (no checkpoint in --out)")
        ckpt = load_checkpoint(last)
        cfg = _resumed_config(ckpt, flags, config_file, last)
    elif _holds_run(out) and not overwrite:
        raise LaptnetError(f"{out}: holds a training run; --resume to continue it or --overwrite to start again")

    dist = init_distributed(cfg.device)
    device = resolve_device(cfg.device, dist)
    precision = resolve_precision(cfg.precision, device)
    workers = cfg.workers if cfg.workers is not None else default_loader_workers(device)  # not saved: per machine
    from rich.console import Console

    console = console or Console(stderr=True)
    show = progress and dist.main
    inputs = open_inputs(dataroot, version, gt_dir, depth_dir, cfg, console if show else None, show)
    grid = inputs.gt.grid
    mcfg = model_config(cfg, grid, len(cfg.classes))
    if ckpt is not None:
        from laptnet_cli.train.checkpoint import check_inputs_match

        check_inputs_match(ckpt, str(last), inputs.gt, inputs.depth)

    from laptnet_cli.model import build_model
    from laptnet_cli.train.batches import (
        TRAIN_LOADER_STREAM,
        Augment,
        EpochOrder,
        EvalSamples,
        SampleReader,
        TrainBatches,
        collate_eval,
        torch_seed,
    )

    torch.manual_seed(cfg.seed)
    model = build_model(mcfg)
    if cfg.pretrained and ckpt is None:
        from laptnet_cli.model import load_pretrained

        report = load_pretrained(model.encoder, cfg.pretrained)
        if not report.fits and not cfg.pretrained_partial:
            raise LaptnetError(f"--pretrained: {cfg.pretrained} does not fit the {cfg.encoder} trunk"
                               f"{f' of width {cfg.encoder_width}' if cfg.encoder == 'resnet18' else ''}: "
                               f"{_pretrained_summary(report)}; pass --pretrained-partial to train on with the "
                               "rest random")
        if show:
            console.print(f"--pretrained {cfg.pretrained}: {_pretrained_summary(report)}")
    channels_last = True
    model = model.to(device)
    if channels_last:
        model = model.to(memory_format=torch.channels_last)
    optimizer = torch.optim.Adam(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    scaler = torch.amp.GradScaler("cuda", enabled=precision == "fp16")
    start_step, best = 0, {"step": None, "mean_iou": None}
    if ckpt is not None:
        model.load_state_dict(ckpt["state_dict"])
        optimizer.load_state_dict(ckpt["optimizer"])
        if ckpt.get("scaler") and precision == "fp16":
            scaler.load_state_dict(ckpt["scaler"])
        torch.set_rng_state(ckpt["torch_rng"])
        start_step, best = int(ckpt["step"]), dict(ckpt.get("best") or best)

    net = model
    if dist.world > 1:
        from torch.nn.parallel import DistributedDataParallel

        net = DistributedDataParallel(model, device_ids=[device.index] if device.type == "cuda" else None)

    order = EpochOrder(inputs.shard_of, cfg.seed, cfg.batch_size, dist.world)
    total_steps = cfg.steps if cfg.steps is not None else (cfg.epochs or 1) * order.steps_per_epoch
    if ckpt is not None and start_step == total_steps:  # a --resume retry of a finished run: nothing to do
        if show:
            console.print(f"{out}: finished at step {start_step} of {total_steps}; nothing to do", markup=False,
                          highlight=False, soft_wrap=True)
        return {"out": str(out), "steps": start_step, "best": best, "last": ckpt.get("val"), "precision": precision,
                "device": str(device), "skipped": []}
    if start_step > total_steps:
        raise LaptnetError(
            f"{last}: already at step {start_step} of {total_steps}; give a larger --steps/--epochs to go on"
        )
    reader = SampleReader(
        inputs.dataset, inputs.gt.out, inputs.depth.out, cfg.classes, cfg.downsample, inputs.preprocessing, grid
    )
    augment = Augment() if cfg.augment else Augment.off()
    loader_opts = _loader_options(workers, device)
    if loader_opts.get("worker_init_fn") is not None:  # SIGTERM to the process group: the trainer's (_stop_says)
        from functools import partial

        loader_opts["worker_init_fn"] = partial(_worker_ignores_sigterm, loader_opts["worker_init_fn"])
    # Each DataLoader has its own generator (an iterator draws its workers' base seed from it, from
    # torch's global generator without one), seeded from (seed, step): see torch_seed.
    train_loader = torch.utils.data.DataLoader(
        TrainBatches(reader, inputs.train_tokens, order, start_step, total_steps, augment, dist.rank, cfg.on_error),
        batch_size=None,
        shuffle=False,
        generator=torch.Generator().manual_seed(torch_seed(cfg.seed, start_step, dist.rank, TRAIN_LOADER_STREAM)),
        **loader_opts,
    )
    val_loader = None
    if inputs.val_tokens:
        val_loader = torch.utils.data.DataLoader(
            EvalSamples(reader, inputs.val_tokens[dist.rank :: dist.world], cfg.on_error),
            batch_size=cfg.batch_size,
            shuffle=False,
            collate_fn=collate_eval,
            generator=torch.Generator(),  # seeded before each validation (_train_steps)
            **loader_opts,
        )
    pos_weight = torch.full((len(cfg.classes), 1, 1), float(cfg.pos_weight), device=device)
    loss_fn = torch.nn.BCEWithLogitsLoss(pos_weight=pos_weight)

    lock = None
    if dist.main:
        from laptnet_cli.shards import OutputLock

        lock = OutputLock(out).acquire()  # released when train() returns or the process ends
    try:
        if dist.main:
            _prepare_run_folder(out, ckpt, start_step, overwrite or started_over)
            if started_over and show:
                console.print(f"--resume: {out} has no checkpoint yet (stopped before its first); starting at step 0")
            _write_run_info(out, cfg, mcfg, precision, device, dist, dataroot, version, gt_dir, depth_dir, inputs,
                            order, total_steps)
        if show:
            console.print(
                f"training {cfg.model} ({cfg.encoder}, C={cfg.channels}, factors {list(cfg.downsample)}) on "
                f"{len(inputs.train_tokens)} samples, {order.steps_per_epoch} steps/epoch x batch {cfg.batch_size}"
                f"{f' x {dist.world} ranks' if dist.world > 1 else ''}; device {device}, {precision}; "
                f"steps {start_step} -> {total_steps}"
            )
        return _train_steps(net, model, optimizer, scaler, loss_fn, train_loader, val_loader, cfg, mcfg, inputs,
                            order, dist, device, precision, channels_last, start_step, total_steps, best, out,
                            console, show)
    finally:
        if lock is not None:
            lock.release()


def _prepare_run_folder(out: Path, ckpt, start_step: int, replace: bool) -> None:
    """Under the lock: refuse a run another process started meanwhile; clear a replaced run, or
    cut a resumed one back to its checkpoint."""
    if ckpt is None and not replace and _holds_run(out):
        raise LaptnetError(f"{out}: holds a training run; --resume to continue it or --overwrite to start again")
    from laptnet_cli.outputs import mark_folder
    from laptnet_cli.shards import remove_stale_temporaries

    mark_folder(out, RUN_KIND)

    remove_stale_temporaries(out, ".*.tmp-*", everything=True)  # torn writes of a killed run (we hold the lock)
    if ckpt is None:
        for name in ("metrics.jsonl", "skipped.jsonl", "last.pt", "best.pt"):
            (out / name).unlink(missing_ok=True)
    else:
        _truncate_metrics(out / "metrics.jsonl", start_step, ckpt.get("val"))
        _truncate_metrics(out / "skipped.jsonl", start_step)


def _write_run_info(out, cfg, mcfg, precision, device, dist, dataroot, version, gt_dir, depth_dir, inputs, order,
                    total_steps) -> None:
    run_info = {
        "config": cfg.to_dict(),
        "model_config": mcfg.to_dict(),
        "precision": precision,
        "device": str(device),
        "world_size": dist.world,
        "dataset": {"dataroot": str(Path(dataroot).resolve()), "version": version},
        "gt": str(Path(gt_dir).resolve()),
        "depth": str(Path(depth_dir).resolve()),
        "train_samples": len(inputs.train_tokens),
        "val_samples": len(inputs.val_tokens),
        "steps_per_epoch": order.steps_per_epoch,
        "total_steps": total_steps,
    }
    from laptnet_cli.shards import atomic_write_bytes

    atomic_write_bytes(out / "config.json", (json.dumps(run_info, indent=2) + "\n").encode())


#: The kind of a run folder (spec §8): its marker in RUN/.laptnet/kind.json.
RUN_KIND = "laptnet-run"


def _holds_run(out: Path) -> bool:
    return out.is_dir() and ((out / "last.pt").exists() or (out / "metrics.jsonl").exists())


def _train_steps(net, model, optimizer, scaler, loss_fn, train_loader, val_loader, cfg, mcfg, inputs, order, dist,
                 device, precision, channels_last, start_step, total_steps, best, out, console, show) -> dict:
    """The loop of :func:`train`: steps, validation, checkpoints, skipped-sample records."""
    import torch

    from laptnet_cli.model import set_stochastic_generator
    from laptnet_cli.runtime import progress_bar
    from laptnet_cli.train.batches import STOCHASTIC_DEPTH_STREAM, VAL_LOADER_STREAM, batch_problems, torch_seed

    net.train()
    # The model's random draws (EfficientNet's stochastic depth) come from this generator, seeded
    # from (seed, step) before every step: a resumed run draws exactly what an uninterrupted one did.
    draws = torch.Generator(device=device)
    set_stochastic_generator(model, draws)
    where = {"step": start_step, "saved": start_step or None}  # for the message of a stop (_stop_says)
    losses, window_start, window_samples = [], time.perf_counter(), 0
    step = start_step
    last_val = None
    skipped_all = list(inputs.skipped) if start_step == 0 else []
    pending_skips = [{"step": 0, **entry} for entry in skipped_all]
    with _stop_says(where, console, dist.main), progress_bar("train", console, show) as bar:
        task = bar.add_task("train", total=total_steps, completed=start_step, rate="")
        for batch in train_loader:
            problems = batch_problems(batch)
            pending_skips += [{"step": step + 1, "split": cfg.split, **entry} for entry in problems]
            skipped_all += problems
            batch = to_device(batch, device, channels_last)
            draws.manual_seed(torch_seed(cfg.seed, step + 1, dist.rank, STOCHASTIC_DEPTH_STREAM))
            with autocast(device, precision):
                logits = forward(net, batch, cfg.downsample)
                loss = loss_fn(logits.float(), batch["target"])
            optimizer.zero_grad(set_to_none=True)
            scaler.scale(loss).backward()
            scaler.unscale_(optimizer)
            torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip)
            scaler.step(optimizer)
            scaler.update()
            step += 1
            where["step"] = step
            value = float(loss.detach())
            if not np.isfinite(value):
                raise LaptnetError(f"training diverged at step {step}: loss is {value} (lower --lr?)")
            losses.append(value)
            window_samples += batch["target"].shape[0] * dist.world
            rate = window_samples / max(time.perf_counter() - window_start, 1e-9)
            bar.update(task, completed=step, rate=f"loss {value:.4f}  {rate:.2f} samples/s")
            if step % cfg.val_every == 0 or step == total_steps:
                line = {
                    "step": step,
                    "epoch": step / order.steps_per_epoch,
                    "loss": float(np.mean(losses)),
                    "samples_per_second": rate,
                }
                if val_loader is not None:
                    val_skipped = []
                    val_loader.generator.manual_seed(torch_seed(cfg.seed, step, dist.rank, VAL_LOADER_STREAM))
                    acc = evaluate_iou(
                        net, val_loader, device, precision, cfg.downsample, cfg.classes, dist, channels_last,
                        val_skipped,
                    )
                    line.update(iou=acc.iou(), mean_iou=acc.mean_iou(), val_samples=acc.samples)
                    pending_skips += [{"step": step, "split": cfg.val_split, "sample_token": e["sample_token"],
                                       "reason": e["reason"]} for e in val_skipped]
                    skipped_all += val_skipped
                    last_val = line
                    if acc.mean_iou() is not None and (best["mean_iou"] is None or acc.mean_iou() > best["mean_iou"]):
                        best = {"step": step, "mean_iou": acc.mean_iou()}
                if pending_skips:
                    line["skipped"] = len(pending_skips)
                from laptnet_cli.train.checkpoint import check_finite_weights

                check_finite_weights(model, step, out)  # every rank (same weights): no checkpoint of inf/NaN weights
                if dist.main:
                    payload = _payload(model, optimizer, scaler, cfg, mcfg, inputs, step, order, best, line)
                    from laptnet_cli.train.checkpoint import save_checkpoint

                    _append_lines(out / "skipped.jsonl", pending_skips)  # before the checkpoint that covers them
                    if best["step"] == step or not (out / "best.pt").exists():
                        save_checkpoint(out / "best.pt", payload)
                    save_checkpoint(out / "last.pt", payload)
                    where["saved"] = step
                    _append_lines(out / "metrics.jsonl", [line])
                    if show:
                        bar.console.print(_line_text(line))
                pending_skips = []
                losses, window_start, window_samples = [], time.perf_counter(), 0
    if dist.world > 1:
        _record_rank_weights(model, dist, out)
    if show and skipped_all:
        distinct = sorted({e["sample_token"]: e["reason"] for e in skipped_all}.items())
        console.print(f"skipped {len(skipped_all)} sample load(s), {len(distinct)} distinct sample(s), after data "
                      f"errors (--on-error skip; one line each in {out / 'skipped.jsonl'}):")
        for token, reason in distinct[:10]:
            console.print(f"  {token}: {reason}", markup=False, highlight=False)
    return {
        "out": str(out),
        "steps": step,
        "best": best,
        "last": last_val,
        "precision": precision,
        "device": str(device),
        "skipped": skipped_all,
    }


class _Terminated(BaseException):
    """SIGTERM in the training process (raised by the handler of :func:`_stop_says`)."""


@contextmanager
def _stop_says(where: dict, console, say: bool):
    """While training, SIGTERM (what a batch scheduler sends first) and Ctrl-C end the run with one
    line saying where it stands ("terminated at step N; last checkpoint at step M, --resume to go
    on") and exit status 143 or 130 (a SystemExit). ``where``: {"step", "saved"}, kept up to date
    by the loop. The SIGTERM handler is installed only for the loop (main thread only), then the
    one before it is put back; a loader worker forked meanwhile ignores SIGTERM (it dies with its
    parent)."""
    import signal
    import threading

    owner = os.getpid()

    def on_sigterm(signum, frame):
        if os.getpid() != owner:
            return
        where["terminated"] = True
        raise _Terminated

    installed = threading.current_thread() is threading.main_thread()
    old = signal.signal(signal.SIGTERM, on_sigterm) if installed else None
    try:
        yield
    except (KeyboardInterrupt, _Terminated, RuntimeError) as exc:
        # a loader worker killed by the same SIGTERM can surface first, as torch's RuntimeError
        if isinstance(exc, RuntimeError) and not where.get("terminated"):
            raise
        what, status = ("interrupted", 130) if isinstance(exc, KeyboardInterrupt) else ("terminated", 143)
        saved = where["saved"]
        after = (f"last checkpoint at step {saved}, --resume to go on" if saved is not None
                 else "no checkpoint yet (--resume starts again at step 0)")
        if say:
            console.print(f"{what} at step {where['step']}; {after}", markup=False, highlight=False, soft_wrap=True)
        raise SystemExit(status) from None
    finally:
        if installed:
            signal.signal(signal.SIGTERM, old if old is not None else signal.SIG_DFL)


def _worker_ignores_sigterm(init, worker_id: int) -> None:
    """``worker_init_fn`` of the training DataLoaders: a SIGTERM sent to the whole process group (a
    batch scheduler) is for the training process to handle (:func:`_stop_says`); a worker that died
    of it first would end the run with torch's "worker killed" error instead. Workers still die
    with their parent (``init``: :func:`laptnet_cli.runtime.loader_worker_init`)."""
    import signal

    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    init(worker_id)


def _append_lines(path: Path, lines: list) -> None:
    """Append JSON lines, flushed to disk (a torn last line of a killed run is dropped on resume)."""
    if not lines:
        return
    with open(path, "a") as f:
        f.write("".join(json.dumps(line) + "\n" for line in lines))
        f.flush()
        os.fsync(f.fileno())


def _record_rank_weights(model, dist: Dist, out: Path) -> None:
    """Gather a sha256 of every rank's weights; rank 0 writes RUN/distributed.json. Ranks of one
    DistributedDataParallel run must hold identical weights: this makes that checkable."""
    import hashlib

    import torch.distributed as tdist

    digest = hashlib.sha256()
    for key, value in sorted(model.state_dict().items()):
        digest.update(key.encode())
        digest.update(value.detach().cpu().contiguous().numpy().tobytes())
    hashes = [None] * dist.world
    tdist.all_gather_object(hashes, digest.hexdigest())
    if dist.main:
        from laptnet_cli.shards import atomic_write_bytes

        info = {"world_size": dist.world, "weights_sha256": hashes, "identical": len(set(hashes)) == 1}
        atomic_write_bytes(out / "distributed.json", (json.dumps(info, indent=2) + "\n").encode())
    tdist.barrier()


def default_loader_workers(device) -> int:
    """Loader processes when --workers is not given: 2 on a CPU (measured: loading a sample is ~20 ms
    against a step of seconds, and more workers take cores from the step), and on a GPU every core
    of this job's allocation (at most 8), where loading is what keeps the device busy."""
    from laptnet_cli.runtime import default_workers

    return default_workers() if device.type == "cuda" else min(2, default_workers())


def _loader_options(workers: int | None, device) -> dict:
    from functools import partial

    from laptnet_cli.runtime import loader_worker_init, worker_context

    workers = 0 if workers is None else int(workers)
    opts = {"num_workers": workers, "pin_memory": device.type == "cuda"}
    if workers:
        opts.update(prefetch_factor=2, multiprocessing_context=worker_context(), persistent_workers=False,
                    worker_init_fn=partial(loader_worker_init, os.getpid()))
    return opts


def _payload(model, optimizer, scaler, cfg, mcfg, inputs, step, order, best, line) -> dict:
    import torch

    grid = inputs.gt.grid
    return {
        "model": cfg.model,
        "model_config": mcfg.to_dict(),
        "train_config": cfg.to_dict(),
        "classes": list(cfg.classes),
        "grid": {**grid.to_dict(), "zbound": list(cfg.zbound)},
        "preprocessing": inputs.preprocessing.to_dict(),
        "downsample": list(cfg.downsample),
        "lidar": inputs.depth.manifest.get("lidar"),
        "raster_rule": inputs.gt.manifest.get("raster_rule", "exact"),
        "dataset": inputs.gt.manifest.get("dataset"),
        "step": int(step),
        "epoch": step / order.steps_per_epoch,
        "state_dict": {k: v.detach().cpu() for k, v in model.state_dict().items()},
        "optimizer": optimizer.state_dict(),
        "scaler": scaler.state_dict() if scaler.is_enabled() else None,
        "torch_rng": torch.get_rng_state(),
        "best": dict(best),
        "val": line,
    }


def _resumed_config(ckpt: dict, flags: dict, config_file, where) -> TrainConfig:
    """The checkpoint's config; explicit options may change only what a resume can change."""
    from laptnet_cli.train.config import read_config_file

    saved = TrainConfig.from_dict(ckpt["train_config"])
    given = dict(read_config_file(config_file)) if config_file else {}
    given.update({k: v for k, v in flags.items() if v is not None})
    data = saved.to_dict()
    for key, value in given.items():
        normal = list(value) if isinstance(value, tuple) else value
        if key in RESUMABLE_CHANGES:
            data[key] = value
        elif normal != data.get(key):
            raise LaptnetError(
                f"--{key.replace('_', '-')}: {normal!r} differs from the resumed run's {data.get(key)!r} ({where})"
            )
    if "steps" in given and given["steps"] is not None:
        data["epochs"] = None
    if "epochs" in given and given["epochs"] is not None:
        data["steps"] = None
    return TrainConfig.from_dict(data)


def _truncate_metrics(path: Path, step: int, restore: dict | None = None) -> None:
    """Drop lines written after the checkpoint being resumed (a run killed between the two) and a
    torn last line; ``restore``: the checkpoint's own line, put back when the kill came before it."""
    if not path.exists() and restore is None:
        return
    kept = []
    for text in path.read_text().splitlines() if path.exists() else []:
        try:
            line = json.loads(text)
        except ValueError:
            continue  # cut off mid-write
        if isinstance(line, dict) and isinstance(line.get("step"), int) and line["step"] <= step:
            kept.append(line)
    if restore is not None and not any(line["step"] == step for line in kept):
        kept.append(restore)
    from laptnet_cli.shards import atomic_write_bytes

    atomic_write_bytes(path, "".join(json.dumps(line) + "\n" for line in kept).encode())


def _pretrained_summary(report) -> str:
    """Weights loaded / not in the file / of another shape, file tensors not used; the first keys of each."""
    return report.summary()


def _line_text(line: dict) -> str:
    text = f"step {line['step']}  loss {line['loss']:.4f}  {line['samples_per_second']:.2f} samples/s"
    if "iou" in line:
        ious = "  ".join(f"{k} {100 * v:.1f}" if v is not None else f"{k} -" for k, v in line["iou"].items())
        text += f"  val IoU %: {ious}"
    return text
