"""``laptnet viz``: PNG pictures of samples (cameras, depth, GT, prediction) and of training curves,
as laptnet_cli/pictures.py draws them: which samples, which checkpoints' predictions, and where the files go.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from laptnet_cli.batches.forward import Predictor
from laptnet_cli.errors import LaptnetError
from laptnet_cli.outputs import VIZ_KIND  # the kind of a folder of viz pictures (spec §8)
from laptnet_cli.pictures import metrics_picture, sample_picture, sample_title


def write_png(path: Path, image: np.ndarray) -> None:
    import cv2

    from laptnet_cli.shards import atomic_write_bytes

    ok, data = cv2.imencode(".png", image)
    if not ok:
        raise LaptnetError(f"{path}: PNG encoding failed")
    atomic_write_bytes(Path(path), data.tobytes())




def select_samples(dataset, samples=None, scene=None, split=None, condition=None, limit=None) -> list:
    """The tokens to draw: the ``samples`` tokens, then the samples of ``scene`` and/or ``split`` ("all":
    every split) in dataset order, of the scenes matching ``condition`` (spec §5) when set, the first
    ``limit`` of them when set."""
    from laptnet_cli.conditions import matches_condition

    if not samples and not scene and not split:
        raise LaptnetError("--sample, --scene or --split: say which sample(s) to draw")
    if (condition or limit is not None) and not (scene or split):
        raise LaptnetError("--condition and --limit: pick among the samples of --split or --scene")
    if limit is not None and limit < 1:
        raise LaptnetError(f"--limit: {limit} is not a positive number of samples")
    if condition:
        matches_condition("", condition)  # LaptnetError for a condition that is not a single word
    tokens = list(samples or [])
    if scene or split:
        if scene:
            names = {s.name for s in dataset.scenes}
            if scene not in names:
                raise LaptnetError(
                    f"--scene: no scene '{scene}' in {dataset.version} (scenes: {', '.join(sorted(names)[:10])} ...)"
                )
        picks = [
            s for s in dataset.samples(None if split in (None, "all") else [split])
            if (not scene or s.scene_name == scene) and (not condition or matches_condition(s.scene_description,
                                                                                          condition))
        ]
        if not picks:
            what = " and ".join(t for t in (f"scene '{scene}'" if scene else "", f"split '{split}'" if split else "",
                                             f"condition '{condition}'" if condition else "") if t)
            from laptnet_cli.conditions import misspelt_builtin

            hint = misspelt_builtin(condition) if condition else ""
            raise LaptnetError(f"no sample of {dataset.version} matches {what}{hint}")
        tokens += [s.token for s in picks[:limit]]
    return tokens


def _checkpoint_label(path: Path, ckpt: dict) -> str:
    """``laptnet (run laptnet/best.pt, step 800)``: the model, its run folder and file, its step."""
    model = ckpt.get("model") or ckpt["model_config"].get("model", "model")
    path = Path(path).absolute()
    return f"{model} (run {path.parent.name}/{path.name}, step {ckpt['step']})"


def draw_samples(
    dataroot, version, gt_dir, out, depth_dir=None, checkpoint=None, samples=None, scene=None, device="auto",
    prefix: str = "", split=None, condition=None, limit=None,
) -> list:
    """Write one PNG per sample (``samples`` tokens, and/or the samples of ``scene`` / ``split``, see
    :func:`select_samples`; file names start with ``prefix``); returns the paths. ``checkpoint``: one path
    or a list of them; each one's prediction gets its own row of panels in the same picture."""
    from laptnet_cli.depth.format import DepthMaps
    from laptnet_cli.gt.format import GroundTruth
    from laptnet_cli.nuscenes import NuScenesDataset
    from laptnet_cli.outputs import check_output_folder

    if checkpoint is None:
        checkpoints = []
    elif isinstance(checkpoint, str | Path):
        checkpoints = [Path(checkpoint)]
    else:
        checkpoints = [Path(c) for c in checkpoint]
    if not samples and not scene and not split:
        raise LaptnetError("--sample, --scene or --split: say which sample(s) to draw")
    inputs = [("--dataroot", dataroot), ("--gt", gt_dir), ("--depth", depth_dir)]
    from laptnet_cli.run_folder import checkpoint_run_input

    inputs += [checkpoint_run_input(c) for c in checkpoints]  # RUN/viz/ allowed, RUN/best.pt never (spec §8)
    check_output_folder(out, VIZ_KIND, "--out", tuple(inputs), command="viz", inside_runs=True)
    dataset = NuScenesDataset(dataroot, version)
    gt = GroundTruth.open(gt_dir)
    depth = DepthMaps.open(depth_dir) if depth_dir else None
    ckpts = []
    if checkpoints:
        from laptnet_cli.checkpoint import check_inputs_match, load_checkpoint

        for path in checkpoints:  # check_inputs_match: --depth for a model that reads depth maps
            ckpt = load_checkpoint(path)
            check_inputs_match(ckpt, str(path), gt, depth)
            ckpts.append((path, ckpt))
    tokens = select_samples(dataset, samples, scene, split, condition, limit)
    for token in tokens:
        dataset.sample(token)  # LaptnetError for an unknown token
        if token not in gt:
            raise LaptnetError(f"{Path(gt_dir) / 'manifest.json'}: no ground truth for sample {token}")
    predictors = []
    if ckpts:
        from laptnet_cli.device import Dist, resolve_device

        dev = resolve_device(device, Dist())
        predictors = [(_checkpoint_label(path, ckpt), Predictor(ckpt, dataset, gt, depth, dev)) for path, ckpt in ckpts]
    models = ", ".join(label for label, _ in predictors)
    points_of = next((p.reader.points for _, p in predictors if "points" in p.reader.reads), None)
    out = Path(out)
    pictures = []  # every picture is drawn before any is written: a bad image leaves no partial set
    for token in tokens:
        sample = dataset.sample(token)
        title = sample_title(sample)
        image = sample_picture(
            dataset, token, gt, depth.get(token) if depth else None, depth.preprocessing if depth else None,
            predictions=[(label, predict(token)) for label, predict in predictors],
            title=f"{title} | {models}" if models else title,
            points=None if points_of is None else points_of(token),  # (P, F): the first point model's own points
        )
        pictures.append((out / f"{prefix}{sample.scene_name}_{sample.timestamp}_{token[:8]}.png", image))
    from laptnet_cli.outputs import mark_folder

    mark_folder(out, VIZ_KIND)
    for path, image in pictures:
        write_png(path, image)
    return [path for path, _ in pictures]


def draw_metrics(run, out=None) -> Path:
    """RUN/metrics.jsonl -> a PNG (default RUN/metrics.png)."""
    import sys

    from laptnet_cli.run_folder import RunFolder

    folder = RunFolder(run)
    # a run killed mid-write leaves a torn last line; --resume drops it too
    lines = folder.metrics_lines(tolerate_torn_last=True, warn=lambda text: print(text, file=sys.stderr))
    if not lines:
        raise LaptnetError(f"{folder.metrics}: no metrics yet")
    target = folder.metrics_png  # a file of the run's own layout (docs/train.md), beside metrics.jsonl
    if out:
        from laptnet_cli.outputs import check_output_folder, mark_folder

        check_output_folder(out, VIZ_KIND, "--out", (("--run", folder.path),), command="viz")
        mark_folder(out, VIZ_KIND)
        target = Path(out) / RunFolder.METRICS_PNG
    write_png(target, metrics_picture(lines))
    return target
