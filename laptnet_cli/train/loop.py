"""The training loop of ``laptnet train``: steps, validation, checkpoints, and what a stop says."""

from __future__ import annotations

import os
import time
from contextlib import contextmanager, nullcontext
from typing import TYPE_CHECKING

import numpy as np

from laptnet_cli.batches.collate import to_device
from laptnet_cli.batches.forward import forward
from laptnet_cli.device import Dist, autocast
from laptnet_cli.errors import LaptnetError
from laptnet_cli.train.board import board_line, board_pictures, open_board
from laptnet_cli.train.schedule import lr_factor

if TYPE_CHECKING:
    from laptnet_cli.train.state import RunContext, TrainState


def evaluate_iou(model, loader, device, precision: str, factors, classes, dist: Dist, channels_last: bool,
                 skipped: list | None = None):
    """(IoUCounts of one row and region, samples counted) over a loader of EvalSamples (each rank its
    share, summed across ranks). Samples the loader skipped (``--on-error skip``) are appended to ``skipped``."""
    import torch

    from laptnet_cli.batches.collate import batch_problems
    from laptnet_cli.iou import IoUCounts, reduce_sum

    counts, samples = IoUCounts(1, 1, len(classes)), 0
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
            counts.add(logits.float() > 0, batch["target"] > 0.5)
            samples += int(batch["target"].shape[0])
    model.train(was_training)
    if dist.world > 1:
        counts.all_reduce()
        samples = int(reduce_sum([samples])[0])
    return counts, samples


def run_steps(state: TrainState, run: RunContext, train_loader, val_loader) -> dict:
    """The loop of :func:`laptnet_cli.train.stage.train`: steps from ``state.step`` to
    ``run.total_steps``, validation and checkpoints every ``--val-every`` (and ``--save-every``),
    loss lines every ``--log-every``, skipped-sample records, and a last line naming the checkpoints."""
    import torch

    from laptnet_cli.model import set_stochastic_generator
    from laptnet_cli.runtime import progress_bar

    state.net.train()
    # The model's random draws (EfficientNet's stochastic depth) come from this generator, seeded
    # from (seed, step) before every step: a resumed run draws exactly what an uninterrupted one did.
    draws = torch.Generator(device=run.device)
    set_stochastic_generator(state.model, draws)
    where = {"step": state.step, "saved": state.step or None}  # for the message of a stop (_stop_says)
    tally = _Tally.begin(run, state.step)
    tally.board = open_board(run, state.step)
    tally.reader = train_loader.dataset.reader  # the run's SampleReader: the pictures' samples (train/board.py)
    stop = _stop_says(where, run.console, run.dist.main, run.resume_with)
    with stop, progress_bar("train", run.console, run.show) as bar:
        task = bar.add_task("train", total=run.total_steps, completed=state.step, rate="")
        for batch in train_loader:
            if where.get("terminated"):  # SIGTERM came while the batch loaded: stop before the step
                raise _Terminated
            value, samples = _train_step(state, run, batch, draws, tally)
            where["step"] = state.step
            if not np.isfinite(value):
                raise LaptnetError(f"training diverged at step {state.step}: loss is {value} (lower --lr?)")
            rate = tally.add(value, samples * run.dist.world)
            bar.update(task, completed=state.step, rate=f"loss {value:.4f}  {rate:.2f} samples/s")
            if _is_checkpoint_step(state.step, run):
                _checkpoint(state, run, val_loader, tally, where, bar)
                tally.new_window()  # and the log window: a resumed run's log lines are the same
            elif run.cfg.log_every and state.step % run.cfg.log_every == 0:
                _log_line(state, run, tally)
                tally.new_log_window()
            if where.get("terminated") and state.step < run.total_steps:
                raise _Terminated
    if tally.board is not None:
        tally.board.close()
    if run.dist.world > 1:
        _record_rank_weights(state.model, run)
    _say_skipped(run, tally.skipped)
    _say_where_it_ends(state, run, val_loader is not None)
    return run.summary(state.step, state.best, state.last_val, tally.skipped)


def _is_checkpoint_step(step: int, run: RunContext) -> bool:
    """Validate and checkpoint every --val-every steps, every --save-every steps (kept as step-N.pt),
    and at the end."""
    cfg = run.cfg
    return step % cfg.val_every == 0 or step == run.total_steps or bool(cfg.save_every and step % cfg.save_every == 0)


def _log_line(state: TrainState, run: RunContext, tally: _Tally) -> None:
    """Every --log-every steps (not a checkpoint step, which has its own line): the mean loss and
    samples/s since the last log or checkpoint line, appended to metrics.jsonl (no "iou": readers
    tell the two apart by it) and, when the console is not a terminal (a scheduler's log, ``> log``;
    a terminal has the progress bar), printed as one plain line with the time left."""
    step = state.step
    rate = tally.log_samples / max(time.perf_counter() - tally.log_start, 1e-9)
    line = {"step": step, "epoch": step / run.order.steps_per_epoch, "loss": float(np.mean(tally.log_losses)),
            "samples_per_second": rate}
    if not run.dist.main:
        return
    run.folder.append_metrics(line)
    board_line(tally.board, line, state.optimizer.param_groups[0]["lr"])
    if run.show and not run.console.is_terminal:
        steps_per_second = len(tally.log_losses) / max(time.perf_counter() - tally.log_start, 1e-9)
        eta = _duration((run.total_steps - step) / max(steps_per_second, 1e-9))
        run.console.print(f"step {step}/{run.total_steps}  loss {line['loss']:.4f}  {rate:.2f} samples/s  ETA {eta}",
                          markup=False, highlight=False, soft_wrap=True)


def _duration(seconds: float) -> str:
    """``0:04:05`` (hours:minutes:seconds), ``2d 3:04:05`` past a day."""
    seconds = int(round(min(seconds, 1e9)))
    days, rest = divmod(seconds, 86400)
    hours, rest = divmod(rest, 3600)
    text = f"{hours}:{rest // 60:02d}:{rest % 60:02d}"
    return f"{days}d {text}" if days else text


def _say_where_it_ends(state: TrainState, run: RunContext, validated: bool) -> None:
    """The last line of a finished run: which checkpoint is best and where the files are."""
    if not run.show:
        return
    if not validated:
        text = f"no validation split: last.pt at step {state.step} in {run.out}"
    else:
        best_step, mean = state.best["step"], state.best["mean_iou"]
        if best_step is None:  # no mean IoU yet (no class has a positive cell): best.pt is the first checkpoint
            from laptnet_cli.checkpoint import load_checkpoint

            best_step = int(load_checkpoint(run.folder.best, check_weights=False)["step"])
        iou = f"mean IoU {mean:.3f}" if mean is not None else "no mean IoU"
        text = f"best.pt at step {best_step} ({iou}) in {run.out}; last.pt at step {state.step}"
    run.console.print(text, markup=False, highlight=False, soft_wrap=True)


class _Tally:
    """The loop's running records: skipped samples (all of this run, and those not yet written to
    RUN/skipped.jsonl) and the losses and samples/s of the window since the last checkpoint."""

    def __init__(self, skipped: list, pending: list):
        self.skipped, self.pending = skipped, pending
        self.board = None  # --tensorboard's SummaryWriter (rank 0)
        self.reader = None  # the run's SampleReader, for the board's pictures
        self.new_window()

    @classmethod
    def begin(cls, run: RunContext, start_step: int) -> _Tally:
        """A run from step 0 starts with the samples open_inputs left out; a resumed one wrote them."""
        skipped = list(run.inputs.skipped) if start_step == 0 else []
        return cls(skipped, [{"step": 0, **entry} for entry in skipped])

    def new_window(self) -> None:
        self.losses, self.window_start, self.window_samples, self.rate = [], time.perf_counter(), 0, 0.0
        self.new_log_window()

    def new_log_window(self) -> None:
        """The window of a --log-every line: since the last log or checkpoint line."""
        self.log_losses, self.log_start, self.log_samples = [], time.perf_counter(), 0

    def add(self, loss: float, samples: int) -> float:
        """One step's loss and samples (all ranks); returns the window's samples/s."""
        self.losses.append(loss)
        self.log_losses.append(loss)
        self.window_samples += samples
        self.log_samples += samples
        self.rate = self.window_samples / max(time.perf_counter() - self.window_start, 1e-9)
        return self.rate

    def skips(self, problems: list, **fields) -> None:
        self.pending += [{**fields, **entry} for entry in problems]
        self.skipped += problems


def _train_step(state: TrainState, run: RunContext, batch: dict, draws, tally: _Tally) -> tuple[float, int]:
    """One optimiser step on ``batch``; returns (its loss, its samples)."""
    from laptnet_cli.batches.collate import batch_problems
    from laptnet_cli.batches.order import STOCHASTIC_DEPTH_STREAM, torch_seed

    cfg = run.cfg
    tally.skips(batch_problems(batch), step=state.step + 1, split=cfg.split)
    batch = to_device(batch, run.device, run.channels_last)
    state.optimizer.zero_grad(set_to_none=True)
    lr = cfg.lr * lr_factor(cfg.lr_schedule, state.step, run.total_steps)
    for group in state.optimizer.param_groups:
        group["lr"] = lr
    # --accumulate N: the loader's batch holds N micro-batches of --batch-size; each one's loss is
    # divided by N, so the summed gradients are the mean over the N (all of the same size).
    micro = split_batch(batch, cfg.accumulate)
    loss = 0.0
    for i, part in enumerate(micro):
        stream = STOCHASTIC_DEPTH_STREAM + (i << 8)  # micro-batch 0: the stream of a plain step
        draws.manual_seed(torch_seed(cfg.seed, state.step + 1, run.dist.rank, stream))
        last = i == len(micro) - 1
        sync = nullcontext() if last or run.dist.world == 1 else state.net.no_sync()  # DDP: reduce once
        with sync:
            with autocast(run.device, run.precision):
                logits = forward(state.net, part, cfg.downsample)
                part_loss = state.loss_fn(logits.float(), part["target"]) / len(micro)
            state.scaler.scale(part_loss).backward()
        loss = loss + part_loss.detach()
    state.scaler.unscale_(state.optimizer)
    clip_gradients(list(state.model.parameters()), cfg.grad_clip)
    state.scaler.step(state.optimizer)
    state.scaler.update()
    state.step += 1
    return float(loss.detach()), batch["target"].shape[0]


def clip_gradients(parameters: list, max_norm: float) -> None:
    """``torch.nn.utils.clip_grad_norm_(parameters, max_norm)``, the same gradients to the bit, without
    its multiplication of every gradient by 1.0 when the total norm is within ``max_norm`` and the
    gradients are on a CPU. torch multiplies by the factor clamped to 1 so as never to wait for a
    device to say whether to; on a CPU the answer costs nothing, and the multiplication (one op per
    tensor, ~120 for the demo models) was 0.5-1 % of a quick-demo step (docs/train.md)."""
    import torch

    grads = [p.grad for p in parameters if p.grad is not None]
    if not grads:
        return
    norm = torch.nn.utils.get_total_norm(grads)
    if all(g.device.type == "cpu" for g in grads) and bool(max_norm / (norm + 1e-6) >= 1.0):
        return  # torch's factor, torch.clamp(max_norm / (norm + 1e-6), max=1.0), is exactly 1 (never for NaN)
    torch.nn.utils.clip_grads_with_norm_(parameters, max_norm, norm)


def split_batch(batch: dict, n: int) -> list:
    """A collated batch of n * B samples -> n batches of B, in order (``points`` by ``points_batch``)."""
    if n == 1:
        return [batch]
    size = batch["target"].shape[0] // n
    parts = []
    for i in range(n):
        part = {k: v[i * size:(i + 1) * size] for k, v in batch.items() if k not in ("points", "points_batch")}
        if "points" in batch:
            keep = (batch["points_batch"] >= i * size) & (batch["points_batch"] < (i + 1) * size)
            part["points"], part["points_batch"] = batch["points"][keep], batch["points_batch"][keep] - i * size
        parts.append(part)
    return parts


def _checkpoint(state: TrainState, run: RunContext, val_loader, tally: _Tally, where: dict, bar) -> None:
    """Validate (when there is a validation split), then on rank 0 write skipped.jsonl's new lines,
    best.pt (a new best, or none yet), the step checkpoint (--save-every), last.pt and the metrics
    line, in that order."""
    from laptnet_cli.checkpoint import check_finite_weights

    step, folder = state.step, run.folder
    line = {
        "step": step,
        "epoch": step / run.order.steps_per_epoch,
        "loss": float(np.mean(tally.losses)),
        "samples_per_second": tally.rate,
    }
    if val_loader is not None:
        line.update(_validate(state, run, val_loader, tally))
        state.last_val = line
    if tally.pending:
        line["skipped"] = len(tally.pending)
    check_finite_weights(state.model, step, folder)  # every rank (same weights): no checkpoint of inf/NaN weights
    if run.dist.main:
        payload = state.payload(run, line)
        folder.append_skipped(tally.pending)  # before the checkpoint that covers them
        if state.best["step"] == step or not folder.best.exists():
            folder.save_checkpoint(folder.best, payload)
        if run.cfg.save_every and step % run.cfg.save_every == 0:
            folder.save_checkpoint(folder.step_checkpoint(step), payload)
        folder.save_checkpoint(folder.last, payload)
        where["saved"] = step
        folder.append_metrics(line)
        board_line(tally.board, line, state.optimizer.param_groups[0]["lr"], flush=True)
        board_pictures(tally.board, state, run, tally.reader)
        if run.show:
            bar.console.print(_line_text(line), soft_wrap=True)  # one line of a log file, not cut at 80 columns
    tally.pending = []


def _validate(state: TrainState, run: RunContext, val_loader, tally: _Tally) -> dict:
    """IoU on the validation split (its loader seeded from the step); a new best is kept in ``state``."""
    from laptnet_cli.batches.order import VAL_LOADER_STREAM, torch_seed

    cfg, step, val_skipped = run.cfg, state.step, []
    val_loader.generator.manual_seed(torch_seed(cfg.seed, step, run.dist.rank, VAL_LOADER_STREAM))
    counts, samples = evaluate_iou(state.net, val_loader, run.device, run.precision, cfg.downsample, cfg.classes,
                                   run.dist, run.channels_last, val_skipped)
    tally.pending += [{"step": step, "split": cfg.val_split, "sample_token": e["sample_token"], "reason": e["reason"]}
                      for e in val_skipped]
    tally.skipped += val_skipped
    mean = counts.mean_iou()
    if mean is not None and (state.best["mean_iou"] is None or mean > state.best["mean_iou"]):
        state.best = {"step": step, "mean_iou": mean}
    return {"iou": counts.by_class(cfg.classes), "mean_iou": mean, "val_samples": samples}


def _say_skipped(run: RunContext, skipped: list) -> None:
    if not (run.show and skipped):
        return
    distinct = sorted({e["sample_token"]: e["reason"] for e in skipped}.items())
    run.console.print(f"skipped {len(skipped)} sample load(s), {len(distinct)} distinct sample(s), after data errors "
                      f"(--on-error skip; one line each in {run.folder.skipped}):")
    for token, reason in distinct[:10]:
        run.console.print(f"  {token}: {reason}", markup=False, highlight=False)


class _Terminated(BaseException):
    """SIGTERM in the training process (raised by the handler of :func:`_stop_says`)."""


@contextmanager
def _stop_says(where: dict, console, say: bool, resume_with: str = "--resume"):
    """While training, SIGTERM (what a batch scheduler sends first) and Ctrl-C end the run with one
    line saying where it stands ("terminated at step N; last checkpoint at step M, --resume to go
    on") and exit status 143 or 130 (a SystemExit). ``where``: {"step", "saved"}, kept up to date
    by the loop; ``resume_with``: how to go on (``--resume``; the demo: rerun its command). The SIGTERM
    handler is installed only for the loop (main thread only), then the
    one before it is put back; a loader worker forked meanwhile ignores SIGTERM (it dies with its
    parent). The handler only marks ``where``: the loop stops at the next step boundary, never in
    the middle of receiving a batch from a worker (cut there, the worker's fd-passing thread
    printed a traceback after the message)."""
    import signal
    import threading

    owner = os.getpid()

    def on_sigterm(signum, frame):
        if os.getpid() == owner:
            where["terminated"] = True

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
        after = (f"last checkpoint at step {saved}, {resume_with} to go on" if saved is not None
                 else f"no checkpoint yet ({resume_with} starts again at step 0)")
        if say:
            console.print(f"{what} at step {where['step']}; {after}", markup=False, highlight=False, soft_wrap=True)
        raise SystemExit(status) from None
    finally:
        if installed:
            signal.signal(signal.SIGTERM, old if old is not None else signal.SIG_DFL)


def _record_rank_weights(model, run: RunContext) -> None:
    """Gather a sha256 of every rank's weights; rank 0 writes RUN/distributed.json. Ranks of one
    DistributedDataParallel run must hold identical weights: this makes that checkable."""
    import hashlib

    import torch.distributed as tdist

    digest = hashlib.sha256()
    for key, value in sorted(model.state_dict().items()):
        digest.update(key.encode())
        digest.update(value.detach().cpu().contiguous().numpy().tobytes())
    hashes = [None] * run.dist.world
    tdist.all_gather_object(hashes, digest.hexdigest())
    if run.dist.main:
        run.folder.write_distributed({"world_size": run.dist.world, "weights_sha256": hashes,
                                      "identical": len(set(hashes)) == 1})
    tdist.barrier()


def _line_text(line: dict) -> str:
    text = f"step {line['step']}  loss {line['loss']:.4f}  {line['samples_per_second']:.2f} samples/s"
    if "iou" in line:
        ious = "  ".join(f"{k} {100 * v:.1f}" if v is not None else f"{k} -" for k, v in line["iou"].items())
        text += f"  val IoU %: {ious}"
    return text
