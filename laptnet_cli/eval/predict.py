"""eval's pass of one checkpoint over its samples (:func:`count_checkpoint`), through the forward pass shared
with viz and validation (batches/forward.py)."""

from __future__ import annotations

#: eval --fold-bn: the folded model's logits on the first batch must be within FOLD_TOLERANCE[precision] x
#: (1 + max |logit|) of the unfolded model's, else eval runs unfolded. fp32: the fold only rounds differently
#: (about 1e-6 of that); bf16/fp16: each model rounds its own activations (about 2e-2 of that measured, as
#: far as bf16 is from fp32), while a wrong fold is off by the order of the logits themselves.
FOLD_TOLERANCE = {"fp32": 1e-4, "bf16": 5e-2, "fp16": 5e-2}


def fold_checked(model, run, logits, console, precision: str = "fp32"):
    """A copy of ``model`` with its BatchNorms folded (laptnet_cli/model/fold.py) when its logits of the
    batch that ``run`` forwards (under the caller's autocast) equal ``logits`` to FOLD_TOLERANCE; else the
    model unfolded. (A copy: its new weights are never in autocast's cache of the old ones' casts.)"""
    import copy

    from laptnet_cli.model.fold import batchnorm_pairs, fold_batchnorm

    pairs = batchnorm_pairs(model, run)
    if not pairs:
        return model
    folded = copy.deepcopy(model)
    fold_batchnorm(folded, pairs)
    with_fold = run(folded).float()
    bound = FOLD_TOLERANCE[precision] * (1 + float(logits.float().abs().max()))
    if float((with_fold - logits.float()).abs().max()) <= bound:
        return folded
    if console is not None:
        console.print("eval: BatchNorm folding moved the logits beyond its tolerance; evaluating unfolded",
                      markup=False, highlight=False)
    return model


def count_checkpoint(k: int, path, ckpt: dict, inp, opts, dev, dropped, console, blank=()):
    """Checkpoint ``k``'s one pass over the evaluated samples (``inp``: :class:`~laptnet_cli.eval.inputs.EvalInputs`)
    with the cameras ``blank`` failed (``--drop-cameras``, :class:`~laptnet_cli.batches.reader.SampleReader`):
    per ``--min-visibility`` K (``inp.min_visibility``) the :class:`~laptnet_cli.iou.IoUCounts` of every
    (condition, region) row, regions being the whole grid then the range bands, counted with K's ignore mask
    (eval/protocols.py); predictions are written as they come (``--save-predictions``). A sample whose
    images fail to load is marked in ``dropped`` and listed once in ``inp.skipped``. Returns ``(counts,
    tcounts)``, lists over K: tcounts the :class:`~laptnet_cli.eval.thresholds.ThresholdCounts` of
    ``--thresholds`` (None without)."""
    import numpy as np
    import torch

    from laptnet_cli.batches.collate import batch_problems, collate_eval, to_device
    from laptnet_cli.batches.forward import forward
    from laptnet_cli.batches.reader import EvalSamples, SampleReader
    from laptnet_cli.checkpoint import model_from_checkpoint
    from laptnet_cli.device import (
        autocast,
        default_loader_workers,
        keep_step_memory,
        loader_options,
        resolve_precision,
        threads_for_step,
    )
    from laptnet_cli.eval.predictions import PredictionWriter
    from laptnet_cli.eval.protocols import box_flags, ignore_mask
    from laptnet_cli.eval.thresholds import ThresholdCounts, probability_levels
    from laptnet_cli.iou import IoUCounts
    from laptnet_cli.model import ModelConfig
    from laptnet_cli.regions import band_masks
    from laptnet_cli.runtime import progress_bar

    gt, depth = inp.gt, inp.depth
    classes = tuple(ckpt["classes"])
    prec = resolve_precision(opts.precision, dev)
    model = model_from_checkpoint(ckpt, dev)
    factors = tuple(int(d) for d in ckpt["downsample"])
    from laptnet_cli.preprocessing import ImagePreprocessing

    preprocessing = ImagePreprocessing.from_dict(ckpt["preprocessing"], str(path))  # the depth folder's, checked
    levels = list(inp.min_visibility)
    masked = any(levels)
    reader = SampleReader.for_model(ModelConfig.from_dict(ckpt["model_config"]), inp.dataset, gt.out,
                                    depth.out if depth is not None else None, classes, preprocessing, gt.grid,
                                    visibility=masked, blank_cameras=blank)
    masks = np.concatenate([np.ones((1, gt.grid.H, gt.grid.W), bool), band_masks(gt.grid, inp.bands)])
    regions = torch.from_numpy(masks).to(dev)  # (1 + n_bands, H, W)
    boxes = box_flags(classes, gt)
    counts = [IoUCounts(len(inp.conditions), len(regions), len(classes)) for _ in levels]
    tcounts = [ThresholdCounts(len(inp.conditions), len(regions), len(classes)) if inp.thresholds else None
               for _ in levels]
    preds_writer = PredictionWriter(opts.save_predictions, len(inp.ckpts), k, ckpt, path, gt, inp.conditions,
                                    inp.samples, inp.dataset, opts.split, opts.probabilities, blank)
    workers = opts.workers if opts.workers is not None else default_loader_workers(dev)
    threads_for_step(dev, workers, opts.threads)  # the forward's threads: the cores the loader workers leave
    keep_step_memory(dev)  # on a CPU: each batch's forward reuses the memory the one before freed (as train)
    onnx = None
    if opts.runtime == "onnxruntime":  # the same forward, exported as laptnet export does, run by onnxruntime
        from laptnet_cli.export.runtime import OnnxForward

        onnx = OnnxForward(ckpt, str(path), torch.get_num_threads())
    loader = torch.utils.data.DataLoader(EvalSamples(reader, [s.token for s in inp.samples], opts.on_error),
                                         batch_size=opts.batch_size, shuffle=False, collate_fn=collate_eval,
                                         **loader_options(workers, dev))
    with progress_bar(f"eval {path.name}", console, opts.progress) as bar, torch.no_grad():
        task = bar.add_task("eval", total=len(inp.samples), rate="")
        folded = not opts.fold_bn
        for batch in loader:
            problems = batch_problems(batch)
            for entry in problems:
                if not dropped[entry["index"]]:
                    dropped[entry["index"]] = True
                    inp.skipped.append({"sample_token": entry["sample_token"], "reason": entry["reason"]})
            preds_writer.skip([entry["index"] for entry in problems])
            bar.update(task, advance=len(problems))
            if "target" not in batch:
                continue
            idx = batch["index"].numpy()
            batch = to_device(batch, dev, True)
            with autocast(dev, prec):
                if onnx is not None:  # the forward in onnxruntime (the model exported as laptnet export does)
                    logits = onnx(batch)
                else:
                    logits = forward(model, batch, factors)
                    if not folded:  # the first batch: fold BatchNorm, checked against these logits
                        model = fold_checked(model, lambda m, b=batch: forward(m, b, factors), logits, console,
                                             prec)
                        folded = True
            pred = logits.float() > 0  # (B, n, H, W)
            true, rows_of = batch["target"] > 0.5, inp.member[idx].astype(np.int64)
            q = probability_levels(logits) if inp.thresholds or opts.probabilities else None  # uint8 (B, n, H, W)
            for level, c, t in zip(levels, counts, tcounts, strict=True):
                ignore = ignore_mask(true, batch["visibility"], boxes, level) if level else None  # (B, n, H, W)
                c.add(pred, true, rows_of, regions, ignore)
                if t is not None:
                    t.add(q, true, rows_of, regions, ignore)
            preds_writer.add(idx, (q if opts.probabilities else pred).cpu().numpy())
            bar.update(task, advance=len(idx))
    preds_writer.finish()
    return counts, tcounts
