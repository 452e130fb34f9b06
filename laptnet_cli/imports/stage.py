"""``laptnet import-checkpoint lss FILE --out CKPT``: a Lift-Splat-Shoot model as a spec §7 checkpoint.

The file is read with ``torch.load(weights_only=True)`` (no code in it runs), converted by
:func:`laptnet_cli.imports.lss.convert` and written atomically as the checkpoint eval, viz and
verify read: model ``lss`` with LSS's trunk numerics (``trunk_style lss``), frustum pixels and
frames, step 0, the classes given (LSS's released model: vehicle), the LSS evaluation
preprocessing of ``--image-size`` (nuScenes' 1600 x 900) to the file's final_dim, and the labels'
rule (``--raster-rule``: ``field``, the labels LSS was trained and scored on).

``--out`` ending in ``.pt`` is that file; any other name is a new training run folder holding it
as ``RUN/last.pt`` and ``RUN/best.pt`` with LSS's recipe as its train config (Adam, lr 1e-3,
weight decay 1e-7, batch 4, gradient clip 5, pos_weight 2.13) and a fresh optimiser, so that
``laptnet train --resume --out RUN --steps N ...`` fine-tunes it.
"""

from __future__ import annotations

from pathlib import Path

from laptnet_cli.errors import LaptnetError

SOURCES = ("lss",)


def read_state_dict(path: Path):
    """``torch.load(path, weights_only=True)``; a one-line LaptnetError naming the file when it cannot."""
    import torch

    if not path.is_file():
        raise LaptnetError(f"{path}: no such file")
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except OSError as exc:
        raise LaptnetError(f"{path}: cannot read ({exc.strerror or exc})") from None
    except Exception as exc:  # noqa: BLE001 - whatever an unreadable or unsafe file makes torch raise
        text = str(exc).strip()
        if "Unsupported global" in text or "weights_only" in text.split("\n", 1)[0]:
            reason = "holds objects that are not tensors (refused for safety: loading it could run code)"
        else:
            reason = (text.splitlines()[0] if text else type(exc).__name__).rstrip(".:")
        raise LaptnetError(f"{path}: not a readable torch state dict ({reason})") from None


def check_output_checkpoint(out: Path, inputs, overwrite: bool) -> Path:
    """The write rule (spec §8) for a checkpoint file: a new file, or with --overwrite a laptnet
    checkpoint; never an input, never a name inside a training run folder (train's own files)."""
    from laptnet_cli.outputs import RUN_KIND, check_not_input, check_output_path, folder_kind

    target = check_output_path(out, "--out", folder=False)
    check_not_input(target, "--out", inputs)
    if folder_kind(target.absolute().parent) == RUN_KIND:
        raise LaptnetError(f"--out {out}: lies inside a training run folder (its checkpoints are train's); choose a "
                           "file outside it (nothing was written)")
    if target.exists():
        from laptnet_cli.checkpoint import load_checkpoint

        try:
            load_checkpoint(target, check_weights=False)
        except LaptnetError:
            raise LaptnetError(f"--out {out}: exists and is not a laptnet checkpoint (laptnet replaces only its own); "
                               "choose another --out (nothing was written)") from None
        if not overwrite:
            raise LaptnetError(f"--out {out}: exists (a laptnet checkpoint); --overwrite replaces it (nothing was "
                               "written)")
    return target.absolute()


def _train_payload(mcfg: dict, classes: list, final_dim, state_dict: dict) -> dict:
    """What ``train --resume`` reads besides the weights: LSS's recipe as a TrainConfig, a fresh
    Adam state for the model's parameters, the RNG; LaptnetError when train would build another model."""
    import torch

    from laptnet_cli.conventions import GridConfig
    from laptnet_cli.model import ModelConfig, build_model
    from laptnet_cli.train.config import TrainConfig, model_config

    cfg = TrainConfig(model="lss", encoder="efficientnet-b0", trunk_style="lss", frustum="lss", frames="lss",
                      classes=tuple(classes), downsample=(16,), channels=mcfg["channels"],
                      decoder_width=mcfg["decoder_width"], zbound=tuple(mcfg["zbound"]), final_dim=tuple(final_dim),
                      lr=1e-3, weight_decay=1e-7, batch_size=4, grad_clip=5.0, pos_weight=2.13)
    grid = GridConfig(tuple(mcfg["xbound"]), tuple(mcfg["ybound"]))
    trained = model_config(cfg, grid, len(classes))
    imported = ModelConfig.from_dict(mcfg)
    differ = []
    if tuple(trained.depth_bins) != tuple(imported.depth_bins):
        differ.append(f"depth bins {list(imported.depth_bins)} (train's {list(trained.depth_bins)})")
    if (imported.head_channels or 512) != (trained.head_channels or 512):
        differ.append(f"head width {imported.head_channels} (train's {trained.head_channels or 512})")
    if differ:
        raise LaptnetError(f"--out: a run folder to fine-tune needs a model laptnet train builds, but the file has "
                           f"{' and '.join(differ)}; give --out FILE.pt to evaluate it (nothing was written)")
    with torch.random.fork_rng(devices=[]):
        model = build_model(trained)
    model.load_state_dict(state_dict)
    optimizer = torch.optim.Adam(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    return {"model_config": trained.to_dict(), "train_config": cfg.to_dict(), "optimizer": optimizer.state_dict(),
            "scaler": None, "torch_rng": torch.get_rng_state(), "best": {"step": 0, "mean_iou": None}, "val": None,
            "epoch": 0.0}


def import_checkpoint(source: str, file: Path, out: Path, classes=("vehicle",), image_size=(1600, 900),
                      raster_rule: str = "field", overwrite: bool = False) -> dict:
    """Convert ``file`` (a state dict of ``source``'s model) into the checkpoint ``out`` (``.pt``) or a
    run folder holding it (any other name); returns a summary."""
    from laptnet_cli.checkpoint import save_checkpoint
    from laptnet_cli.conventions import RASTER_RULES, GridConfig, validate_classes
    from laptnet_cli.imports.lss import convert
    from laptnet_cli.preprocessing import ImagePreprocessing

    if source not in SOURCES:
        raise LaptnetError(f"SOURCE: '{source}' is not one of {', '.join(SOURCES)}")
    if raster_rule not in RASTER_RULES:
        raise LaptnetError(f"--raster-rule: '{raster_rule}' is not one of {', '.join(RASTER_RULES)}")
    classes = list(validate_classes(classes))
    file = Path(file)
    as_run = Path(out).suffix != ".pt"
    if as_run:
        from laptnet_cli.outputs import check_output_folder
        from laptnet_cli.run_folder import RUN_KIND, RunFolder

        folder = RunFolder(check_output_folder(out, RUN_KIND, "--out", [("FILE", file)], overwrite,
                                               command="import-checkpoint"))
        if folder.holds_run() and not overwrite:
            raise LaptnetError(f"--out {out}: holds a training run; --overwrite replaces it (nothing was written)")
        target = folder.last
    else:
        target = check_output_checkpoint(Path(out), [("FILE", file)], overwrite)
    imported = convert(read_state_dict(file), str(file))
    mcfg = imported.model_config
    if mcfg["n_classes"] != len(classes):
        raise LaptnetError(f"--classes: {len(classes)} given ({', '.join(classes)}) but {file} predicts "
                           f"{mcfg['n_classes']} (bevencode.up2.4's outputs)")
    preprocessing = ImagePreprocessing.lss_eval(image_size, imported.final_dim)
    grid = GridConfig(tuple(mcfg["xbound"]), tuple(mcfg["ybound"]))
    payload = {
        "model": "lss",
        "model_config": mcfg,
        "classes": classes,
        "grid": {**grid.to_dict(), "zbound": list(mcfg["zbound"])},
        "preprocessing": preprocessing.to_dict(),
        "downsample": [16],
        "lidar": None,
        "raster_rule": raster_rule,
        "step": 0,
        "state_dict": imported.state_dict,
        "imported": {"source": source, "file": str(file.absolute()), "unused": list(imported.unused)},
    }
    if as_run:
        payload.update(_train_payload(mcfg, classes, imported.final_dim, imported.state_dict))
        folder.prepare(restart=True)
        folder.save_checkpoint(folder.best, payload)
        folder.save_checkpoint(folder.last, payload)
    else:
        save_checkpoint(target, payload)
    return {"out": target, "model_config": mcfg, "preprocessing": preprocessing, "unused": imported.unused,
            "weights": len(imported.state_dict)}
