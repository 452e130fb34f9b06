"""Checkpoints (spec §7): weights plus everything needed to check and reuse them.

A checkpoint is a ``torch.save`` of a plain dict (tensors, numbers, strings, lists), so it loads
with ``weights_only=True`` (no code runs on load). It is written to a temporary name, fsynced and
renamed: a killed run leaves the previous checkpoint, never half of one.
"""

from __future__ import annotations

import io
from pathlib import Path

from laptnet_cli.errors import LaptnetError

FORMAT = "laptnet-checkpoint"
FORMAT_VERSION = 1


def save_checkpoint(path, payload: dict, kept=None) -> None:
    """Write ``payload`` (plus format keys) atomically to ``path``. ``kept``: a function saying what
    the folder still holds, added to the error of a failed write (:meth:`RunFolder.kept_checkpoints`)."""
    import torch

    from laptnet_cli import __version__
    from laptnet_cli.shards import atomic_write_bytes

    path = Path(path)
    buffer = io.BytesIO()
    torch.save({"format": FORMAT, "format_version": FORMAT_VERSION, "tool_version": __version__, **payload}, buffer)
    try:
        atomic_write_bytes(path, buffer.getvalue())
    except OSError as exc:  # disk full, quota, read-only: the temporary is gone, the file there is untouched
        raise LaptnetError(f"{path}: cannot write the checkpoint of step {payload.get('step')} "
                           f"({exc.strerror or exc}){f'; {kept()}' if kept is not None else ''}") from None


def load_checkpoint(path, check_weights: bool = True) -> dict:
    """The dict of a checkpoint file; LaptnetError naming the file when it is missing, corrupt, holds
    objects that are not tensors, lacks a key, has a model_config this tool cannot build or a step that is
    not a count, or (``check_weights``) weights that are not finite or do not fit its model_config: eval, viz,
    verify and --resume all refuse such a file before using it. Its ``train_config`` is not checked here:
    only ``--resume`` reads it (train/stage.py), and ``laptnet verify`` checks it (verify.py)."""
    import torch

    path = Path(path)
    if not path.is_file():
        raise LaptnetError(f"{path}: no such checkpoint file")
    try:
        data = torch.load(path, map_location="cpu", weights_only=True)
    except OSError as exc:
        raise LaptnetError(f"{path}: cannot read ({exc.strerror or exc})") from None
    except Exception as exc:  # noqa: BLE001 - whatever an unreadable file makes torch raise
        raise LaptnetError(f"{path}: {_load_failure(exc)}") from None
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        raise LaptnetError(
            f"{path}: not a laptnet checkpoint (format {data.get('format') if isinstance(data, dict) else None!r})"
        )
    if data.get("format_version") != FORMAT_VERSION:
        raise LaptnetError(f"{path}: unsupported checkpoint format_version {data.get('format_version')}")
    for key in ("model_config", "state_dict", "classes", "grid", "preprocessing", "downsample", "step"):
        if key not in data:
            raise LaptnetError(f"{path}: checkpoint lacks '{key}'")
    _check_contents(data, path, check_weights)
    return data


def _load_failure(exc: Exception) -> str:
    """The reason ``torch.load(weights_only=True)`` failed, in one line: refused objects apart from
    a file that is cut off or not a checkpoint at all."""
    import pickle
    import re

    text = str(exc)
    found = re.search(r"Unsupported global: GLOBAL (\S+)", text)
    if found:
        return (f"holds objects that are not tensors ({found.group(1)}; refused for safety: loading it could run "
                "code); use a checkpoint written by laptnet train")
    if isinstance(exc, EOFError):
        reason = "the file is empty or ends early"
    elif isinstance(exc, pickle.UnpicklingError) and "WeightsUnpickler" in text:
        reason = "its bytes are not a torch.save archive"
    else:  # torch's first sentence, whole (e.g. "PytorchStreamReader failed reading zip archive: ...")
        reason = re.split(r"(?<=\.)\s|\n", text.strip(), maxsplit=1)[0].rstrip(".:") or type(exc).__name__
    return f"not a readable checkpoint (truncated or corrupt?): {reason}; copy or write it again"


def _check_contents(data: dict, path: Path, check_weights: bool) -> None:
    """The keys the commands use: valid model_config, weights all tensors, a step; with ``check_weights``
    also finite and fitting the model the config builds."""
    import torch

    from laptnet_cli.model import ModelConfig

    try:
        mcfg = ModelConfig.from_dict(data["model_config"])
    except (LaptnetError, TypeError, ValueError, AttributeError) as exc:
        raise LaptnetError(f"{path}: model_config: {exc}; not a checkpoint this tool can build") from None
    if data.get("model", mcfg.model) != mcfg.model:
        raise LaptnetError(f"{path}: model '{data.get('model')}' differs from its model_config's '{mcfg.model}'")
    weights = data["state_dict"]
    if not isinstance(weights, dict) or not all(isinstance(v, torch.Tensor) for v in weights.values()):
        raise LaptnetError(f"{path}: 'state_dict' is not a mapping of tensor names to tensors")
    if isinstance(data["step"], bool) or not isinstance(data["step"], int) or data["step"] < 0:
        raise LaptnetError(f"{path}: 'step' must be a whole number >= 0, got {data['step']!r}")
    if not check_weights:
        return
    bad = non_finite_tensors(weights)
    if bad:
        raise LaptnetError(f"{path}: weights are not finite: {_holds_inf(bad)} (a diverged run?); use an earlier "
                           "checkpoint or train again with a lower --lr")
    mismatch = weight_mismatch(mcfg, weights)
    if mismatch:
        raise LaptnetError(f"{path}: weights do not fit its model_config ({mismatch}); the file was edited or mixed "
                           "up: use the checkpoint as laptnet train wrote it")


def read_state_dict(path, option: str = "--pretrained") -> dict:
    """``{name: tensor}`` of a torch state dict file (torchvision's ImageNet weights; a dict holding one under
    ``"state_dict"`` gives that), loaded with ``weights_only=True``; a one-line LaptnetError naming ``option``
    and the file when it cannot be read as one. The model takes the mapping (model/ reads no file)."""
    import torch

    try:
        state = torch.load(Path(path), map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001 - whatever an unreadable file makes torch raise
        reason = str(exc).strip().splitlines()[0] if str(exc).strip() else exc.__class__.__name__
        raise LaptnetError(f"{option}: {path}: cannot read a torch state dict ({reason})") from None
    if isinstance(state, dict) and isinstance(state.get("state_dict"), dict):
        state = state["state_dict"]
    if not isinstance(state, dict) or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise LaptnetError(f"{option}: {path}: not a state dict (expected a mapping of names to tensors)")
    return state


def non_finite_tensors(weights: dict) -> list:
    """Names of the floating-point tensors of a state dict holding inf or NaN, in order."""
    import torch

    return [name for name, value in weights.items()
            if (value.is_floating_point() or value.is_complex()) and not bool(torch.isfinite(value).all())]


def _tensor_list(names: list) -> str:
    return names[0] + (f" (and {len(names) - 1} more tensor(s))" if len(names) > 1 else "")


def _holds_inf(names: list) -> str:
    """``a.weight holds inf or NaN`` / ``a.weight and 3 more tensor(s) hold inf or NaN``."""
    return names[0] + (f" and {len(names) - 1} more tensor(s) hold" if len(names) > 1 else " holds") + " inf or NaN"


def weight_mismatch(mcfg, weights: dict) -> str:
    """'' when ``weights`` fit the model ``mcfg`` builds (same names, same shapes); else the first
    mismatches, e.g. ``decoder.conv1.weight is (8, 16, 3, 3) in the file, the model's is (8, 24, 3, 3)``."""
    import torch

    from laptnet_cli.model import build_model

    with torch.random.fork_rng(devices=[]), torch.no_grad():  # the build's random init leaves the RNG as it was
        want = {k: tuple(v.shape) for k, v in build_model(mcfg).state_dict().items()}
    have = {k: tuple(v.shape) for k, v in weights.items()}
    shapes = [f"{k} is {have[k]} in the file, the model's is {want[k]}"
              for k in want if k in have and have[k] != want[k]]
    missing = [k for k in want if k not in have]
    unexpected = [k for k in have if k not in want]
    parts = []
    if shapes:
        more = f" (+{len(shapes) - 2} more)" if len(shapes) > 2 else ""
        parts.append("size mismatch: " + "; ".join(shapes[:2]) + more)
    if missing:
        parts.append(f"missing: {_tensor_list(missing)}")
    if unexpected:
        parts.append(f"not in the model: {_tensor_list(unexpected)}")
    return "; ".join(parts)


def check_finite_weights(model, step: int, run) -> None:
    """Training, right before a checkpoint: stop (LaptnetError naming the step and the first
    non-finite tensor) rather than write weights holding inf or NaN; the files of ``run`` (a
    :class:`~laptnet_cli.run_folder.RunFolder`) are kept."""
    bad = non_finite_tensors(model.state_dict())
    if bad:
        kept = (f"{run.last} and {run.best.name} of an earlier step are kept" if run.last.exists()
                else "no checkpoint was written")
        raise LaptnetError(f"training diverged at step {step}: {_holds_inf(bad)}; stopped before checkpointing them "
                           f"({kept}); train again with a lower --lr")


def check_inputs_match(ckpt: dict, where: str, gt, depth) -> None:
    """Refuse GT or depth folders that disagree with a checkpoint, naming both values (spec §7).

    ``gt`` is a GroundTruth, ``depth`` a DepthMaps (opened without a preprocessing to compare) or
    None; a model that reads depth maps (laptnet, laptnet-pp) needs one. The depth folder's
    preprocessing must be the checkpoint's whenever one is given to a model that reads images; its
    factors and LiDAR settings matter only to a model that reads its maps.
    """
    from laptnet_cli.conventions import MODEL_READS
    from laptnet_cli.preprocessing import ImagePreprocessing

    reads = MODEL_READS.get(ckpt.get("model_config", {}).get("model", "laptnet"), ("images", "depth"))
    reads_depth = "depth" in reads
    if depth is None and reads_depth:
        raise LaptnetError(f"{where}: a {ckpt['model_config'].get('model')} checkpoint reads depth maps: give --depth "
                           "(a precompute-depth folder)")

    grid = ckpt["grid"]
    for key in ("xbound", "ybound"):
        have = [float(v) for v in getattr(gt.grid, key)]
        want = [float(v) for v in grid[key]]
        if have != want:
            raise LaptnetError(f"{where}: grid {key} {want} differs from {gt.out / 'manifest.json'}'s {have}; "
                               f"make GT of the checkpoint's grid with: {regenerate_gt_command(ckpt, gt)}")
    missing = [c for c in ckpt["classes"] if c not in gt.classes]
    if missing:
        raise LaptnetError(
            f"{where}: classes {', '.join(ckpt['classes'])} but {gt.out / 'manifest.json'} has "
            f"{', '.join(gt.classes)} (missing {', '.join(missing)})"
        )
    rule, gt_rule = ckpt.get("raster_rule", "exact"), gt.manifest.get("raster_rule", "exact")
    if rule != gt_rule:
        raise LaptnetError(f"{where}: trained on '{rule}' labels but {gt.out / 'manifest.json'} has '{gt_rule}'")
    if depth is None or "images" not in reads:  # a LiDAR-only model preprocesses no image
        return
    recorded = ImagePreprocessing.from_dict(ckpt["preprocessing"], where)
    recorded.ensure_same(depth.preprocessing, str(depth.out / "manifest.json"))
    if not reads_depth:
        return
    have = [int(d) for d in depth.manifest["downsample"]]
    lacking = [int(d) for d in ckpt["downsample"] if int(d) not in have]
    if lacking:
        raise LaptnetError(
            f"{where}: needs depth maps at downsample {', '.join(map(str, ckpt['downsample']))} but "
            f"{depth.out / 'manifest.json'} has {', '.join(map(str, have))}"
        )
    lidar, depth_lidar = ckpt.get("lidar"), depth.manifest.get("lidar")
    if lidar is not None and depth_lidar is not None and lidar != depth_lidar:
        raise LaptnetError(
            f"{where}: trained with lidar settings {lidar} but {depth.out / 'manifest.json'} has {depth_lidar}"
        )


def regenerate_gt_command(ckpt: dict, gt) -> str:
    """The ``laptnet gen-gt`` command that makes GT of the checkpoint's grid, classes and label rule from the
    dataset the GT folder ``gt`` was made from (its manifest's), into a new folder beside it."""
    import shlex

    def numbers(values) -> str:
        return " ".join(f"{float(v):g}" for v in values)

    dataset = gt.manifest.get("dataset") or {}
    grid = ckpt["grid"]
    words = ["laptnet gen-gt", "--dataroot", shlex.quote(str(dataset.get("dataroot", "DATAROOT"))),
             "--version", shlex.quote(str(dataset.get("version", "VERSION"))),
             "--out", shlex.quote(str(Path(gt.out).parent / f"{Path(gt.out).name}-{_grid_name(grid)}")),
             "--xbound", numbers(grid["xbound"]), "--ybound", numbers(grid["ybound"]),
             "--classes", ",".join(ckpt["classes"])]
    if ckpt.get("raster_rule", "exact") != "exact":
        words += ["--raster-rule", ckpt["raster_rule"]]
    return " ".join(words)


def _grid_name(grid: dict) -> str:
    """``64m-1m``: a folder suffix for a grid of that extent and cell (x's)."""
    lo, hi, step = (float(v) for v in grid["xbound"])
    return f"{hi - lo:g}m-{step:g}m"


def model_from_checkpoint(ckpt: dict, device, channels_last: bool = True):
    """The model a checkpoint describes, with its weights, on ``device``, in eval mode (eval, viz)."""
    import torch

    from laptnet_cli.model import ModelConfig, build_model

    model = build_model(ModelConfig.from_dict(ckpt["model_config"]))
    try:
        model.load_state_dict(ckpt["state_dict"])
    except RuntimeError as exc:  # load_checkpoint refuses such a file first; a dict built another way lands here
        lines = [line.strip() for line in str(exc).splitlines() if line.strip()]
        reason = lines[1] if len(lines) > 1 else str(exc)
        raise LaptnetError(f"checkpoint: weights do not fit its model_config ({reason})") from None
    model = model.to(device)
    if channels_last:
        model = model.to(memory_format=torch.channels_last)
    return model.eval()
