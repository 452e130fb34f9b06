"""What a training run starts from, rebuilt in the test process for the written-out references of its
steps (tests/test_train.py's DDP by hand, tests/test_train_numerics.py's step by hand): the model as
``--seed`` initialises it and each rank's batches of the epoch order."""

from __future__ import annotations

from dataclasses import dataclass

import torch

VERSION = "v1.0-synth"


@dataclass
class Start:
    cfg: object  # TrainConfig
    model: torch.nn.Module  # initialised from cfg.seed, as train's _build_state does
    ranks: list  # per rank: a TrainBatches (item k: the batch of step k + 1), collated, on the CPU


def run_start(train_inputs: dict, flags: dict, world: int = 1) -> Start:
    """``flags``: TrainConfig keys (those given to ``laptnet train``); ``train_inputs``: the session fixture."""
    from laptnet_cli.batches.augment import Augment
    from laptnet_cli.batches.inputs import open_inputs
    from laptnet_cli.batches.order import EpochOrder, TrainBatches
    from laptnet_cli.batches.reader import SampleReader
    from laptnet_cli.model import build_model
    from laptnet_cli.train.config import TrainConfig, model_config

    cfg = TrainConfig(**flags)
    inputs = open_inputs(train_inputs["root"], VERSION, train_inputs["gt"], train_inputs["depth"], cfg)
    mcfg = model_config(cfg, inputs.gt.grid, len(cfg.classes))
    order = EpochOrder(inputs.shard_of, cfg.seed, cfg.batch_size, world)
    reader = SampleReader.for_model(mcfg, inputs.dataset, inputs.gt.out, inputs.depth.out, cfg.classes,
                                    inputs.preprocessing, inputs.gt.grid)
    augment = Augment() if cfg.augment else Augment.off()
    ranks = [TrainBatches(reader, inputs.train_tokens, order, 0, cfg.steps, augment, rank) for rank in range(world)]
    torch.manual_seed(cfg.seed)
    return Start(cfg, build_model(mcfg), ranks)


def logits_of(model, batch: dict, factors) -> torch.Tensor:
    """The model's logits (B, n, H, W) of a collated CPU batch."""
    from laptnet_cli.batches.collate import to_device
    from laptnet_cli.batches.forward import forward

    return forward(model, to_device(batch, torch.device("cpu"), False), factors)
