"""What a training run carries from step to step (:class:`TrainState`) and what stays fixed for the
whole run (:class:`RunContext`): the two arguments of :func:`laptnet_cli.train.loop.run_steps`."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from laptnet_cli.batches.inputs import Inputs
    from laptnet_cli.batches.order import EpochOrder
    from laptnet_cli.device import Dist
    from laptnet_cli.model import ModelConfig
    from laptnet_cli.run_folder import RunFolder
    from laptnet_cli.train.config import TrainConfig


@dataclass
class RunContext:
    """The fixed facts of one run: its configuration, inputs, data order, where it runs and writes."""

    cfg: TrainConfig
    mcfg: ModelConfig
    inputs: Inputs
    order: EpochOrder
    dist: Dist
    device: Any  # torch.device
    precision: str
    channels_last: bool
    folder: RunFolder
    console: Any  # rich Console
    show: bool  # progress and messages (rank 0 with progress on)
    total_steps: int
    workers: int  # data-loader processes (per machine: not saved)
    priors: Any = None  # float64 (n,): each class's positive fraction in the training GT (when a knob needs it)
    pos_weights: Any = None  # float64 (n,): the BCE positive weight of each class
    resume_with: str = "--resume"  # what a stopped run says to do to go on (the demo: rerun its command)

    @property
    def out(self) -> Path:
        return self.folder.path

    def summary(self, step: int, best: dict, last, skipped: list) -> dict:
        """What :func:`laptnet_cli.train.stage.train` returns."""
        return {"out": str(self.out), "steps": step, "best": best, "last": last, "precision": self.precision,
                "device": str(self.device), "skipped": skipped}


@dataclass
class TrainState:
    """What the steps change: the weights and optimiser (the model, and ``net``: the model or its
    DistributedDataParallel wrapper), the step reached, the best validation so far, the last line."""

    model: Any
    net: Any
    optimizer: Any
    scaler: Any
    loss_fn: Any
    step: int = 0
    best: dict | None = None
    last_val: dict | None = None

    def __post_init__(self):
        if self.best is None:
            self.best = {"step": None, "mean_iou": None}

    def payload(self, run: RunContext, line: dict) -> dict:
        """The checkpoint of this state (spec §7): weights, optimiser, RNG, and what they fit."""
        import torch

        cfg, inputs = run.cfg, run.inputs
        return {
            "model": cfg.model,
            "model_config": run.mcfg.to_dict(),
            "train_config": cfg.to_dict(),
            "classes": list(cfg.classes),
            "grid": {**inputs.gt.grid.to_dict(), "zbound": list(cfg.zbound)},
            "preprocessing": inputs.preprocessing.to_dict(),
            "downsample": list(cfg.downsample),
            "lidar": inputs.depth.manifest.get("lidar") if inputs.depth is not None else None,
            "raster_rule": inputs.gt.manifest.get("raster_rule", "exact"),
            "dataset": inputs.gt.manifest.get("dataset"),
            "step": int(self.step),
            "epoch": self.step / run.order.steps_per_epoch,
            "state_dict": {k: v.detach().cpu() for k, v in self.model.state_dict().items()},
            "optimizer": self.optimizer.state_dict(),
            "scaler": self.scaler.state_dict() if self.scaler.is_enabled() else None,
            "torch_rng": torch.get_rng_state(),
            "best": dict(self.best),
            "val": line,
        }
