"""``laptnet train``: fit LAPTNet (or the LSS baseline) on GT and depth shards, validate, checkpoint.

The run folder's files (config.json, metrics.jsonl, last.pt, best.pt, skipped.jsonl, the lock) are
named and read by :class:`~laptnet_cli.run_folder.RunFolder`; its docstring shows the shape.

At each checkpoint best.pt is written first, then last.pt, then the metrics line: a run killed
anywhere resumes from a last.pt whose best.pt and metrics are at least as new, and the metrics
line a kill cut off is restored from the checkpoint, which carries it.

Determinism: the model is initialised from ``--seed``, the data order of every epoch and every
augmentation draw are functions of (seed, epoch, position), and the checkpoint holds the step,
the optimiser and the RNG state, so on CPU a run stopped and resumed reaches the same weights as
one that never stopped. Under ``torchrun`` the same command runs DistributedDataParallel (gloo on
CPU, NCCL on CUDA); rank 0 writes the run folder.

:func:`train` runs four steps: resolve the options and what a resume starts from
(:func:`_resolve`), open the inputs and fix the run (:func:`_open_run`: a
:class:`~laptnet_cli.train.state.RunContext`), build the model and optimiser with the resumed
state (:func:`_build_state`: a :class:`~laptnet_cli.train.state.TrainState`), build the loaders
(:func:`_loaders`), then run the steps under the folder's lock (:func:`_run_locked`).
"""

from __future__ import annotations

from pathlib import Path

from laptnet_cli.batches.inputs import open_inputs
from laptnet_cli.device import (
    adam_options,
    channels_last_pays,
    default_loader_workers,
    init_distributed,
    loader_options,
    resolve_device,
    resolve_precision,
)
from laptnet_cli.errors import LaptnetError
from laptnet_cli.run_folder import RUN_KIND, RunFolder
from laptnet_cli.train.config import RESUMABLE_CHANGES, TrainConfig, model_config
from laptnet_cli.train.loop import run_steps
from laptnet_cli.train.loss import class_priors, make_loss, prior_bias, resolve_pos_weight, set_head_bias
from laptnet_cli.train.state import RunContext, TrainState

__all__ = ["RUN_KIND", "train"]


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
    resume_with: str = "--resume",
) -> dict:
    """Run (or resume) training; returns a summary dict. ``flags`` are the explicitly given options.
    ``resume_with``: what a stopped run's message tells the user to do to go on (the demo: rerun it).
    ``dataroot``, ``version``, ``gt_dir``, ``depth_dir``: None for not given (with ``resume``: the run's)."""
    recorded = RunFolder(out).recorded_info() if resume else None  # what a --resume reads of RUN/config.json
    sources = data_sources(recorded, {"dataroot": dataroot, "version": version, "gt": gt_dir, "depth": depth_dir},
                           resume)
    cfg, folder, ckpt, started_over = _resolve(sources, out, flags, config_file, resume, overwrite, recorded)
    run = _open_run(cfg, folder, sources, ckpt, progress, console)
    run.resume_with = resume_with
    if run.dist.main and ckpt is None:
        _warn_empty_classes(run)
    state = _build_state(run, ckpt)
    if ckpt is not None and state.step == run.total_steps:  # a --resume retry of a finished run: nothing to do
        if run.show:
            run.console.print(f"{run.out}: finished at step {state.step} of {run.total_steps}; nothing to do",
                              markup=False, highlight=False, soft_wrap=True)
        return run.summary(state.step, state.best, ckpt.get("val"), [])
    if state.step > run.total_steps:
        raise LaptnetError(
            f"{folder.last}: already at step {state.step} of {run.total_steps}; give a larger --steps/--epochs to go on"
        )
    loaders = _loaders(run, state.step)
    return _run_locked(state, run, loaders, sources, ckpt, overwrite or started_over, started_over)


#: The data options and their flags: read from RUN/config.json on --resume when not given.
DATA_OPTIONS = {"dataroot": "--dataroot", "version": "--version", "gt": "--gt", "depth": "--depth"}
DEFAULT_VERSION = "v1.0-trainval"


def data_sources(recorded: dict | None, given: dict, resume: bool) -> dict:
    """``{"dataroot", "version", "gt", "depth"}`` of the run: those given; on --resume the others from the run's
    RUN/config.json (``recorded``, RunFolder.recorded_info). A given one wins (a dataset moved to another disk
    resumes): the checks of the GT and depth folders against the checkpoint (grid, classes, preprocessing,
    dataset version) still apply to it."""
    try:
        recorded = {"dataroot": recorded["dataset"]["dataroot"], "version": recorded["dataset"]["version"],
                    "gt": recorded["gt"], "depth": recorded.get("depth")} if recorded is not None else None
    except (KeyError, TypeError, AttributeError):
        recorded = None  # the checkpoint's own checks report a damaged run; the options are then needed
    sources = dict(given)
    if recorded is not None:
        for key in DATA_OPTIONS:
            if given.get(key) is None:
                sources[key] = recorded[key]
    sources["version"] = sources.get("version") or DEFAULT_VERSION
    missing = [DATA_OPTIONS[k] for k in ("dataroot", "gt") if sources.get(k) is None]
    if missing:
        why = ("--resume reads them from RUN/config.json, which --out does not hold yet" if resume
               else "with --resume they are read from the run's config.json")
        raise LaptnetError(f"{' and '.join(missing)}: needed to train ({why})")
    return sources


def _warn_empty_classes(run: RunContext) -> None:
    """A class without a positive cell in the training samples (a map layer that no map of the
    dataset has, say) cannot be learnt and pulls the mean IoU down: one line each, on stderr."""
    import sys

    gt = run.inputs.gt
    for name in gt.classes_without_positives(run.cfg.classes, run.inputs.train_tokens):
        print(f"warning: --classes: '{name}' has no positive cell in the {len(run.inputs.train_tokens)} training "
              f"samples (split '{run.cfg.split}') of {gt.out / 'manifest.json'}; it cannot be learnt", file=sys.stderr)


def _resolve(sources: dict, out, flags: dict, config_file, resume: bool, overwrite: bool,
             recorded: dict | None = None) -> tuple:
    """``(cfg, folder, ckpt, started_over)``: the configuration (the checkpoint's on --resume), the
    checked output folder, the checkpoint resumed (or None), and whether a --resume starts again
    (killed before its first checkpoint: nothing to keep). ``recorded``: RUN/config.json on a --resume
    (None when it has none)."""
    from laptnet_cli.outputs import check_output_folder
    from laptnet_cli.train.config import build_config, read_config_file

    config = recorded.get("config") if recorded is not None else None
    model = config.get("model") if isinstance(config, dict) else None
    if isinstance(model, str) and flags.get("model") is None and \
            "model" not in (read_config_file(config_file) if config_file else {}):
        # the given options are checked against the run's model (--nsweeps is a pointpillars option), not the default's
        flags = {**flags, "model": model}
    cfg = build_config(flags, config_file)
    inputs = (("--dataroot", sources["dataroot"]), ("--gt", sources["gt"]), ("--depth", sources["depth"]),
              ("--pretrained", cfg.pretrained))
    folder = RunFolder(check_output_folder(out, RUN_KIND, "--out", inputs, overwrite, command="train"))
    ckpt, started_over = None, False
    if resume and not folder.last.exists() and folder.config.exists():
        started_over = True
    elif resume:
        from laptnet_cli.checkpoint import load_checkpoint

        if not folder.last.exists():
            raise LaptnetError(f"{folder.last}: nothing to resume (no checkpoint in --out)")
        ckpt = load_checkpoint(folder.last)
        cfg = _resumed_config(ckpt, flags, config_file, folder.last)
    elif folder.holds_run() and not overwrite:
        raise LaptnetError(f"{folder}: holds a training run; --resume to continue it or --overwrite to start again")
    return cfg, folder, ckpt, started_over


def _open_run(cfg: TrainConfig, folder: RunFolder, sources: dict, ckpt, progress: bool, console) -> RunContext:
    """Where the run runs (ranks, device, precision), its inputs (checked, and against a resumed
    checkpoint), its model config, data order and length."""
    from rich.console import Console

    from laptnet_cli.batches.order import EpochOrder

    dist = init_distributed(cfg.device)
    device = resolve_device(cfg.device, dist)
    precision = resolve_precision(cfg.precision, device)
    workers = cfg.workers if cfg.workers is not None else default_loader_workers(device)  # not saved: per machine
    console = console or Console(stderr=True)
    show = progress and dist.main
    inputs = open_inputs(sources["dataroot"], sources["version"], sources["gt"], sources["depth"], cfg,
                         console if show else None, show)
    mcfg = model_config(cfg, inputs.gt.grid, len(cfg.classes))
    if ckpt is not None:
        from laptnet_cli.checkpoint import check_inputs_match

        check_inputs_match(ckpt, str(folder.last), inputs.gt, inputs.depth)
    # --accumulate N: a step reads N micro-batches, so its loader batch is N x --batch-size samples
    order = EpochOrder(inputs.shard_of, cfg.seed, cfg.batch_size * cfg.accumulate, dist.world)
    total_steps = cfg.steps if cfg.steps is not None else (cfg.epochs or 1) * order.steps_per_epoch
    if cfg.tensorboard and dist.main:  # before anything is written (an optional extra: found, not imported)
        import importlib.util

        if importlib.util.find_spec("tensorboard") is None:
            raise LaptnetError("--tensorboard: needs the tensorboard package (pip install 'laptnet[tensorboard]')")
    priors = None
    if cfg.pos_weight == "auto" or cfg.bias_init == "prior":  # counted on the GT, the same on a resume
        priors = class_priors(inputs.gt, cfg.classes, inputs.train_tokens)
    return RunContext(cfg=cfg, mcfg=mcfg, inputs=inputs, order=order, dist=dist, device=device, precision=precision,
                      channels_last=channels_last_pays(device, precision), folder=folder, console=console, show=show,
                      total_steps=total_steps, workers=workers, priors=priors,
                      pos_weights=resolve_pos_weight(cfg.pos_weight, cfg.classes, priors))


def _build_state(run: RunContext, ckpt) -> TrainState:
    """The model (seeded from --seed; --pretrained trunk weights on a fresh run), optimiser, scaler
    and loss on the run's device; a resumed checkpoint's weights, optimiser, RNG, step and best."""
    import torch

    from laptnet_cli.model import build_model

    cfg = run.cfg
    torch.manual_seed(cfg.seed)
    model = build_model(run.mcfg)
    if cfg.bias_init == "prior" and ckpt is None:
        set_head_bias(model, prior_bias(run.priors))
    if cfg.pretrained and ckpt is None:
        _load_pretrained(model, run)
    model = model.to(run.device)
    if run.channels_last:
        model = model.to(memory_format=torch.channels_last)
    optimizer = torch.optim.Adam(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay,
                                 **adam_options(run.device))  # fused: one op per step (docs/train.md)
    scaler = torch.amp.GradScaler("cuda", enabled=run.precision == "fp16")
    state = TrainState(model=model, net=model, optimizer=optimizer, scaler=scaler, loss_fn=None)
    if ckpt is not None:
        model.load_state_dict(ckpt["state_dict"])
        optimizer.load_state_dict(ckpt["optimizer"])
        if ckpt.get("scaler") and run.precision == "fp16":
            scaler.load_state_dict(ckpt["scaler"])
        torch.set_rng_state(ckpt["torch_rng"])
        state.step, state.best = int(ckpt["step"]), dict(ckpt.get("best") or state.best)
    if run.dist.world > 1:
        from torch.nn.parallel import DistributedDataParallel

        state.net = DistributedDataParallel(model, device_ids=[run.device.index] if run.device.type == "cuda" else None)
    state.loss_fn = make_loss(cfg, run.pos_weights, run.device)
    return state


def _load_pretrained(model, run: RunContext) -> None:
    """--pretrained into the trunk; a file that leaves trunk weights unloaded is refused unless
    --pretrained-partial."""
    from laptnet_cli.checkpoint import read_state_dict
    from laptnet_cli.model import load_pretrained

    cfg = run.cfg
    report = load_pretrained(model.encoder, read_state_dict(cfg.pretrained), str(cfg.pretrained))
    if not report.fits and not cfg.pretrained_partial:
        raise LaptnetError(f"--pretrained: {cfg.pretrained} does not fit the {cfg.encoder} trunk"
                           f"{f' of width {cfg.encoder_width}' if cfg.encoder == 'resnet18' else ''}: "
                           f"{report.summary()}; pass --pretrained-partial to train on with the rest random")
    if run.show:
        run.console.print(f"--pretrained {cfg.pretrained}: {report.summary()}")


def _loaders(run: RunContext, start_step: int) -> tuple:
    """``(train_loader, val_loader)``: this rank's batches from ``start_step`` on, and its share of
    the validation samples (None without a validation split)."""
    import torch

    from laptnet_cli.batches.augment import Augment
    from laptnet_cli.batches.collate import collate_eval
    from laptnet_cli.batches.order import TRAIN_LOADER_STREAM, TrainBatches, torch_seed
    from laptnet_cli.batches.reader import EvalSamples, SampleReader
    from laptnet_cli.device import keep_step_memory, threads_for_step

    cfg, inputs, dist = run.cfg, run.inputs, run.dist
    # The step's intra-op threads: no more than the cores its loader workers leave, so that neither
    # waits for the other (docs/train.md, "Speed on CPUs without bf16").
    threads_for_step(run.device, run.workers, cfg.threads)
    keep_step_memory(run.device)  # on a CPU: each step reuses the memory the one before freed
    # --image-cache MiB shared out among the processes that read (each loader worker fills its own)
    reader = SampleReader.for_model(run.mcfg, inputs.dataset, inputs.gt.out,
                                    inputs.depth.out if inputs.depth is not None else None, cfg.classes,
                                    inputs.preprocessing, inputs.gt.grid,
                                    image_cache=(cfg.image_cache << 20) // max(1, run.workers or 0))
    augment = Augment() if cfg.augment else Augment.off()
    loader_opts = loader_options(run.workers, run.device)
    if loader_opts.get("worker_init_fn") is not None:  # SIGTERM to the process group: the trainer's (_stop_says)
        from functools import partial

        loader_opts["worker_init_fn"] = partial(_worker_ignores_sigterm, loader_opts["worker_init_fn"])
    # Each DataLoader has its own generator (an iterator draws its workers' base seed from it, from
    # torch's global generator without one), seeded from (seed, step): see torch_seed.
    batches = TrainBatches(reader, inputs.train_tokens, run.order, start_step, run.total_steps, augment, dist.rank,
                           cfg.on_error, ncams=cfg.ncams)
    train_loader = torch.utils.data.DataLoader(
        batches, batch_size=None, shuffle=False,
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
    return train_loader, val_loader


def _run_locked(state: TrainState, run: RunContext, loaders: tuple, sources: dict, ckpt, replace: bool,
                started_over: bool) -> dict:
    """Rank 0 takes the folder's lock, prepares the folder and writes config.json; every rank runs
    the steps (:func:`~laptnet_cli.train.loop.run_steps`)."""
    folder, cfg = run.folder, run.cfg
    lock = folder.acquire_lock() if run.dist.main else None  # released when train() returns or the process ends
    try:
        if run.dist.main:
            _prepare_run_folder(folder, ckpt, state.step, replace)
            if started_over and run.show:
                run.console.print(f"--resume: {folder} has no checkpoint yet (stopped before its first); starting "
                                  "at step 0")
            folder.write_config(_run_info(run, sources))
        if run.show:
            run.console.print(
                f"training {cfg.model} ({describe_model(run.mcfg)}) on "
                f"{len(run.inputs.train_tokens)} samples, {run.order.steps_per_epoch} steps/epoch x batch "
                f"{cfg.batch_size}{f' x {cfg.accumulate} micro-batches' if cfg.accumulate > 1 else ''}"
                f"{f' x {run.dist.world} ranks' if run.dist.world > 1 else ''}; device {run.device}, "
                f"{run.precision}; steps {state.step} -> {run.total_steps}", soft_wrap=True
            )
        return run_steps(state, run, *loaders)
    finally:
        if lock is not None:
            lock.release()


def describe_model(mcfg) -> str:
    """The header's words for a model: ``resnet18, C=16, factors [16]``, with its own settings
    (``frustum lss``, ``fusion add``, ``1 sweep, <= 32 points/pillar, xyzit``); no trunk for pointpillars."""
    parts = [] if "images" not in mcfg.reads else [mcfg.encoder]
    parts.append(f"C={mcfg.channels}")
    if "depth" in mcfg.reads:
        parts.append(f"factors {list(mcfg.factors)}")
    if mcfg.trunk_style != "torchvision":
        parts.append(f"trunk style {mcfg.trunk_style}")
    if mcfg.frustum:
        parts.append(f"frustum {mcfg.frustum}")
    if mcfg.frames and mcfg.frames != "laptnet":
        parts.append(f"frames {mcfg.frames}")
    if mcfg.fusion:
        parts.append(f"fusion {mcfg.fusion}")
    if mcfg.lidar:
        sweeps = mcfg.nsweeps
        parts.append(f"{sweeps} sweep{'s' if sweeps > 1 else ''}, <= {mcfg.max_points} points/pillar, "
                     f"{mcfg.point_features}")
    return ", ".join(parts)


def _prepare_run_folder(folder: RunFolder, ckpt, start_step: int, replace: bool) -> None:
    """Under the lock: refuse a run another process started meanwhile; clear a replaced run, or
    cut a resumed one back to its checkpoint."""
    if ckpt is None and not replace and folder.holds_run():
        raise LaptnetError(f"{folder}: holds a training run; --resume to continue it or --overwrite to start again")
    folder.prepare(restart=ckpt is None, step=start_step, restore=ckpt.get("val") if ckpt is not None else None)


def _run_info(run: RunContext, sources: dict) -> dict:
    """RUN/config.json: the resolved options, model config, where it ran, its inputs and sizes."""
    return {
        "config": run.cfg.to_dict(),
        "model_config": run.mcfg.to_dict(),
        "precision": run.precision,
        "device": str(run.device),
        "world_size": run.dist.world,
        "dataset": {"dataroot": str(Path(sources["dataroot"]).resolve()), "version": sources["version"]},
        "gt": str(Path(sources["gt"]).resolve()),
        "depth": str(Path(sources["depth"]).resolve()) if sources["depth"] is not None else None,
        "train_samples": len(run.inputs.train_tokens),
        "val_samples": len(run.inputs.val_tokens),
        "steps_per_epoch": run.order.steps_per_epoch,
        "total_steps": run.total_steps,
        "loss": _loss_info(run),
    }


def _loss_info(run: RunContext) -> dict:
    """config.json's "loss": the loss, each class's positive weight as used (``--pos-weight auto``
    resolved), the training priors when a knob counted them, and the head's starting bias."""
    cfg, classes = run.cfg, run.cfg.classes
    info = {"loss": cfg.loss, "bias_init": cfg.bias_init}
    if cfg.loss == "focal":
        info.update(focal_gamma=cfg.focal_gamma, focal_alpha=cfg.focal_alpha)
    else:
        info["pos_weight"] = dict(zip(classes, map(float, run.pos_weights), strict=True))
    if run.priors is not None:
        info["class_prior"] = dict(zip(classes, map(float, run.priors), strict=True))
        if cfg.bias_init == "prior":
            info["head_bias"] = dict(zip(classes, map(float, prior_bias(run.priors)), strict=True))
    return info


def _worker_ignores_sigterm(init, worker_id: int) -> None:
    """``worker_init_fn`` of the training DataLoaders: a SIGTERM sent to the whole process group (a
    batch scheduler) is for the training process to handle (:func:`_stop_says`); a worker that died
    of it first would end the run with torch's "worker killed" error instead. Workers still die
    with their parent (``init``: :func:`laptnet_cli.runtime.loader_worker_init`)."""
    import signal

    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    init(worker_id)


def _checkpoint_model_settings(ckpt: dict, where) -> dict:
    """The per-model settings of a checkpoint's model as it was built (ModelConfig.from_dict: its defaults
    filled in, xyzi for a point model written before point_features existed), those its model has."""
    from laptnet_cli.conventions import MODEL_SETTINGS
    from laptnet_cli.model import ModelConfig, ModelError

    try:
        mcfg = ModelConfig.from_dict(ckpt["model_config"])
    except (ModelError, KeyError, TypeError, ValueError) as exc:
        raise LaptnetError(f"{where}: model_config: {exc}") from None
    return {name: getattr(mcfg, name) for name in MODEL_SETTINGS if getattr(mcfg, name) is not None}


def _resumed_config(ckpt: dict, flags: dict, config_file, where) -> TrainConfig:
    """The checkpoint's config; explicit options may change only what a resume can change."""
    from laptnet_cli.train.config import read_config_file

    if not isinstance(ckpt.get("train_config"), dict):
        raise LaptnetError(f"{where}: no train_config (not written by laptnet train); cannot resume from it")
    try:
        saved = TrainConfig.from_dict(ckpt["train_config"])
    except (LaptnetError, TypeError, ValueError, AttributeError) as exc:
        raise LaptnetError(f"{where}: train_config: {exc}") from None
    given = dict(read_config_file(config_file)) if config_file else {}
    given.update({k: v for k, v in flags.items() if v is not None})
    data = saved.to_dict()
    for name, value in _checkpoint_model_settings(ckpt, where).items():  # a default as the model was built
        if data.get(name) is None:
            data[name] = value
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
