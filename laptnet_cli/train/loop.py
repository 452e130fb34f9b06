"""The training loop of ``laptnet train``: steps, validation, checkpoints, and what a stop says."""

from __future__ import annotations

import json
import os
import time
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from laptnet_cli.batches.collate import to_device
from laptnet_cli.device import Dist, autocast
from laptnet_cli.errors import LaptnetError
from laptnet_cli.eval.predict import forward


def evaluate_iou(model, loader, device, precision: str, factors, classes, dist: Dist, channels_last: bool,
                 skipped: list | None = None):
    """IoUAccumulator over a loader of EvalSamples (each rank its share, summed across ranks).
    Samples the loader skipped (``--on-error skip``) are appended to ``skipped``."""
    import torch

    from laptnet_cli.batches.collate import batch_problems
    from laptnet_cli.eval.metrics import IoUAccumulator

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


def run_steps(net, model, optimizer, scaler, loss_fn, train_loader, val_loader, cfg, mcfg, inputs, order, dist,
                 device, precision, channels_last, start_step, total_steps, best, out, console, show) -> dict:
    """The loop of :func:`train`: steps, validation, checkpoints, skipped-sample records."""
    import torch

    from laptnet_cli.batches.collate import batch_problems
    from laptnet_cli.batches.order import STOCHASTIC_DEPTH_STREAM, VAL_LOADER_STREAM, torch_seed
    from laptnet_cli.model import set_stochastic_generator
    from laptnet_cli.runtime import progress_bar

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


def _line_text(line: dict) -> str:
    text = f"step {line['step']}  loss {line['loss']:.4f}  {line['samples_per_second']:.2f} samples/s"
    if "iou" in line:
        ious = "  ".join(f"{k} {100 * v:.1f}" if v is not None else f"{k} -" for k, v in line["iou"].items())
        text += f"  val IoU %: {ious}"
    return text
