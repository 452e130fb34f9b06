"""--tensorboard: RUN/tb/'s event files. Per metrics line the loss, samples/s and learning rate, per
validation the IoU of each class and its mean; per checkpoint viz's picture of a few fixed samples
(cameras, ground truth, that step's prediction with its TP/FP/FN panels), as ``laptnet viz`` draws
them from the checkpoint written at that step."""

from __future__ import annotations

from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from laptnet_cli.train.state import RunContext, TrainState

#: Samples pictured at each checkpoint: the first and the middle one of the validation split (of the
#: training split without one), the same at every step so that the pictures show the model learning.
BOARD_PICTURES = 2


def open_board(run: RunContext, start_step: int):
    """A SummaryWriter on RUN/tb/ (rank 0, with --tensorboard; else None); on a resume the events after
    its checkpoint's step, written by the run that was cut off, are purged (TensorBoard's ``purge_step``)."""
    if not (run.cfg.tensorboard and run.dist.main):
        return None
    from torch.utils.tensorboard import SummaryWriter

    return SummaryWriter(log_dir=str(run.folder.tb), purge_step=start_step + 1 if start_step else None)


def board_line(board, line: dict, lr: float, flush: bool = False) -> None:
    """One metrics line as TensorBoard scalars at its step: train/loss, train/samples_per_second,
    train/lr and, on a validation line, val/iou/<class> and val/mean_iou."""
    if board is None:
        return
    step = int(line["step"])
    board.add_scalar("train/loss", line["loss"], step)
    board.add_scalar("train/samples_per_second", line["samples_per_second"], step)
    board.add_scalar("train/lr", lr, step)
    for name, value in (line.get("iou") or {}).items():
        if value is not None:
            board.add_scalar(f"val/iou/{name}", value, step)
    if line.get("mean_iou") is not None:
        board.add_scalar("val/mean_iou", line["mean_iou"], step)
    if flush:
        board.flush()


def picture_tokens(run: RunContext) -> tuple[str, list]:
    """(split, tokens) of the pictured samples: :data:`BOARD_PICTURES` of them, spread over the split."""
    split, tokens = (run.cfg.val_split, run.inputs.val_tokens) if run.inputs.val_tokens else \
        (run.cfg.split, run.inputs.train_tokens)
    picks = sorted({k * len(tokens) // BOARD_PICTURES for k in range(min(BOARD_PICTURES, len(tokens)))})
    return split, [tokens[k] for k in picks]


def sample_label(k: int, split: str, token: str) -> str:
    """The image tag of a pictured sample: ``samples/val_0_<token[:8]>``."""
    return f"samples/{split}_{k}_{token[:8]}"


def board_pictures(board, state: TrainState, run: RunContext, reader) -> None:
    """At a checkpoint: each pictured sample read unaugmented by ``reader`` (the run's SampleReader), the
    model's prediction (eval mode, logit > 0) drawn by :func:`~laptnet_cli.pictures.sample_picture` (viz's drawing), one
    RGB image per sample at the step. The model's train mode and every random stream are left as they were
    (nothing is drawn), so a run with --tensorboard trains exactly as one without."""
    if board is None:
        return
    from laptnet_cli.batches.forward import predict_grids
    from laptnet_cli.pictures import sample_picture, sample_title

    inputs, model, step = run.inputs, state.model, state.step
    reader = reader.detached()  # its own GT/depth readers: the loader's stay as they were
    split, tokens = picture_tokens(run)
    was_training = model.training
    model.eval()
    try:
        for k, token in enumerate(tokens):
            sample = reader.read(token)
            grids = predict_grids(model, sample, run.cfg.downsample, run.cfg.classes, run.device, run.channels_last,
                                  run.precision)
            image = sample_picture(
                inputs.dataset, token, inputs.gt, inputs.depth.get(token) if inputs.depth is not None else None,
                inputs.preprocessing, predictions=[(f"{run.mcfg.model} at step {step}", grids)],
                title=f"{sample_title(inputs.dataset.sample(token))} | step {step}", points=sample.get("points"),
            )  # (h, w, 3) uint8 BGR
            board.add_image(sample_label(k, split, token), image[:, :, ::-1].copy(), step, dataformats="HWC")
    finally:
        model.train(was_training)
    board.flush()
