"""What a model predicts for a batch or a sample: the one forward pass eval, viz and validation share, and
eval's pass of one checkpoint over its samples (:func:`count_checkpoint`)."""

from __future__ import annotations


def forward(model, batch: dict, factors) -> torch.Tensor:  # noqa: F821
    """logits (B, n, H, W) of a device batch, given to the model as its ``reads`` say (images and
    camera geometry, depth maps, LiDAR points: laptnet_cli.model.MODEL_READS). ``model`` may be a
    DistributedDataParallel wrapper."""
    reads = getattr(model, "module", model).reads
    if reads == ("points",):  # the LiDAR-only model
        return model(batch["points"], batch["points_batch"], batch["target"].shape[0])
    depth = {d: batch[f"depth_{d}"] for d in factors} if "depth" in reads else None  # {d: (B, N, fH/d, fW/d)}
    extra = {"points": batch["points"], "points_batch": batch["points_batch"]} if "points" in reads else {}
    return model(batch["images"], depth, batch["inv_intrinsics"], batch["grid_from_cam"], **extra)


class Predictor:
    """{class: bool (H, W)} per sample from a checkpoint (logit > 0); the model is built once."""

    def __init__(self, ckpt: dict, dataset, gt, depth, device):
        from laptnet_cli.batches.reader import SampleReader
        from laptnet_cli.checkpoint import model_from_checkpoint
        from laptnet_cli.model import ModelConfig
        from laptnet_cli.preprocessing import ImagePreprocessing

        self.classes = list(ckpt["classes"])
        self.factors = tuple(int(d) for d in ckpt["downsample"])
        self.device = device
        self.model = model_from_checkpoint(ckpt, device, channels_last=False)
        preprocessing = ImagePreprocessing.from_dict(ckpt["preprocessing"])  # the depth folder's, when given (checked)
        self.reader = SampleReader.for_model(ModelConfig.from_dict(ckpt["model_config"]), dataset, gt.out,
                                             depth.out if depth is not None else None, self.classes, preprocessing,
                                             gt.grid)

    def __call__(self, token: str) -> dict:
        import torch

        from laptnet_cli.batches.collate import collate, to_device
        from laptnet_cli.eval.predict import forward

        batch = to_device(collate([self.reader.read(token)]), self.device, False)
        with torch.no_grad():
            logits = forward(self.model, batch, self.factors)[0].float().cpu().numpy()
        return {name: logits[j] > 0 for j, name in enumerate(self.classes)}


def count_checkpoint(k: int, path, ckpt: dict, inp, opts, dev, dropped, console):
    """Checkpoint ``k``'s one pass over the evaluated samples (``inp``: :class:`~laptnet_cli.eval.inputs.EvalInputs`):
    the :class:`~laptnet_cli.eval.metrics.IoUCounts` of every (condition, region) row, regions being the whole
    grid then the range bands; predictions are written as they come (``--save-predictions``). A sample whose
    images fail to load is marked in ``dropped`` and listed once in ``inp.skipped``."""
    import numpy as np
    import torch

    from laptnet_cli.batches.collate import batch_problems, collate_eval, to_device
    from laptnet_cli.batches.reader import EvalSamples, SampleReader
    from laptnet_cli.checkpoint import model_from_checkpoint
    from laptnet_cli.device import (
        autocast,
        default_loader_workers,
        loader_options,
        resolve_precision,
        threads_for_step,
    )
    from laptnet_cli.eval.metrics import IoUCounts
    from laptnet_cli.eval.predictions import PredictionWriter
    from laptnet_cli.eval.regions import band_masks
    from laptnet_cli.model import ModelConfig
    from laptnet_cli.runtime import progress_bar

    gt, depth = inp.gt, inp.depth
    classes = tuple(ckpt["classes"])
    prec = resolve_precision(opts.precision, dev)
    model = model_from_checkpoint(ckpt, dev)
    factors = tuple(int(d) for d in ckpt["downsample"])
    from laptnet_cli.preprocessing import ImagePreprocessing

    preprocessing = ImagePreprocessing.from_dict(ckpt["preprocessing"], str(path))  # the depth folder's, checked
    reader = SampleReader.for_model(ModelConfig.from_dict(ckpt["model_config"]), inp.dataset, gt.out,
                                    depth.out if depth is not None else None, classes, preprocessing, gt.grid)
    masks = np.concatenate([np.ones((1, gt.grid.H, gt.grid.W), bool), band_masks(gt.grid, inp.bands)])
    regions = torch.from_numpy(masks).to(dev)  # (1 + n_bands, H, W)
    counts = IoUCounts(len(inp.conditions), len(regions), len(classes))
    preds_writer = PredictionWriter(opts.save_predictions, len(inp.ckpts), k, ckpt, path, gt, inp.conditions,
                                    inp.samples, inp.dataset, opts.split)
    workers = opts.workers if opts.workers is not None else default_loader_workers(dev)
    threads_for_step(dev, workers, opts.threads)  # the forward's threads: the cores the loader workers leave
    onnx = None
    if opts.runtime == "onnxruntime":  # the same forward, exported as laptnet export does, run by onnxruntime
        from laptnet_cli.export.runtime import OnnxForward

        onnx = OnnxForward(ckpt, str(path), torch.get_num_threads())
    loader = torch.utils.data.DataLoader(EvalSamples(reader, [s.token for s in inp.samples], opts.on_error),
                                         batch_size=opts.batch_size, shuffle=False, collate_fn=collate_eval,
                                         **loader_options(workers, dev))
    with progress_bar(f"eval {path.name}", console, opts.progress) as bar, torch.no_grad():
        task = bar.add_task("eval", total=len(inp.samples), rate="")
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
                logits = forward(model, batch, factors) if onnx is None else onnx(batch)
            pred = logits.float() > 0  # (B, n, H, W)
            counts.add(pred, batch["target"] > 0.5, inp.member[idx].astype(np.int64), regions)
            preds_writer.add(idx, pred.cpu().numpy())
            bar.update(task, advance=len(idx))
    preds_writer.finish()
    return counts
