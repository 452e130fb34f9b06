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
from pathlib import Path

from laptnet_cli.batches.inputs import open_inputs
from laptnet_cli.device import (
    default_loader_workers,
    init_distributed,
    loader_options,
    resolve_device,
    resolve_precision,
)
from laptnet_cli.errors import LaptnetError
from laptnet_cli.train.config import RESUMABLE_CHANGES, TrainConfig, model_config
from laptnet_cli.train.loop import run_steps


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

    from laptnet_cli.batches.augment import Augment
    from laptnet_cli.batches.collate import collate_eval
    from laptnet_cli.batches.order import TRAIN_LOADER_STREAM, EpochOrder, TrainBatches, torch_seed
    from laptnet_cli.batches.reader import EvalSamples, SampleReader
    from laptnet_cli.model import build_model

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
    loader_opts = loader_options(workers, device)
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
            generator=torch.Generator(),  # seeded before each validation (run_steps)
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
        return run_steps(net, model, optimizer, scaler, loss_fn, train_loader, val_loader, cfg, mcfg, inputs,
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


def _worker_ignores_sigterm(init, worker_id: int) -> None:
    """``worker_init_fn`` of the training DataLoaders: a SIGTERM sent to the whole process group (a
    batch scheduler) is for the training process to handle (:func:`_stop_says`); a worker that died
    of it first would end the run with torch's "worker killed" error instead. Workers still die
    with their parent (``init``: :func:`laptnet_cli.runtime.loader_worker_init`)."""
    import signal

    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    init(worker_id)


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


