"""The training configuration: built-in defaults < ``--config FILE.toml`` < command-line flags.

One dataclass, serialised into every checkpoint. Keys of the TOML file are the option names
(``batch_size`` or ``batch-size``); an unknown key is an error naming the file and the key.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields
from pathlib import Path

from laptnet_cli.conventions import (
    DEFAULT_CLASSES,
    DEFAULT_ZBOUND,
    FRAMES_CHOICES,
    FRUSTUM_CHOICES,
    FUSION_CHOICES,
    MODEL_NAMES,
    MODEL_SETTINGS,
    POINT_FEATURE_CHOICES,
    TRUNK_STYLES,
)
from laptnet_cli.errors import LaptnetError

MODELS = MODEL_NAMES
FRUSTUMS = FRUSTUM_CHOICES
FUSIONS = FUSION_CHOICES
ENCODERS = ("efficientnet-b0", "resnet18")
PRECISIONS = ("auto", "fp32", "bf16", "fp16")
#: --lr-schedule: ``constant`` (the LSS recipe's) or ``cosine`` (a linear warm-up over the first
#: WARMUP_FRACTION of the steps, then a half cosine to near 0 at the last step; laptnet_cli/train/schedule.py).
LR_SCHEDULES = ("constant", "cosine")
#: Options that a resumed run may change; any other explicit flag must equal the checkpoint's.
#: (``threads`` too: a different count only rounds the float sums differently.)
RESUMABLE_CHANGES = {"steps", "epochs", "val_every", "log_every", "save_every", "workers", "device", "precision",
                     "on_error", "threads", "image_cache", "tensorboard"}


@dataclass
class TrainConfig:
    """Everything that decides a training run (see ``laptnet train --help`` for each option)."""

    model: str = "laptnet"
    encoder: str = "efficientnet-b0"
    classes: tuple = DEFAULT_CLASSES
    downsample: tuple = (16,)
    channels: int = 64
    encoder_width: int = 64
    decoder_width: int = 64
    zbound: tuple = DEFAULT_ZBOUND
    steps: int | None = None
    epochs: int | None = None
    batch_size: int = 4
    lr: float = 1e-3
    lr_schedule: str = "constant"
    weight_decay: float = 1e-7
    grad_clip: float = 5.0
    pos_weight: float | str | dict = 2.13  # a number (every class), "auto" or {class: weight} (train/loss.py)
    loss: str = "bce"  # bce or focal
    focal_gamma: float = 2.0
    focal_alpha: float = 0.25
    bias_init: str = "default"  # default (zero, torch's init) or prior: log(p / (1 - p)) of the training prior
    accumulate: int = 1  # micro-batches of --batch-size per optimiser step
    tensorboard: bool = False  # RUN/tb/ event files (the optional extra laptnet[tensorboard])
    ncams: int | None = None  # cameras (random, of the sample's) each training sample sees; None: all
    precision: str = "auto"
    device: str = "auto"
    workers: int | None = None
    threads: int | None = None  # intra-op CPU threads of the step; None: the cores the loader workers leave
    image_cache: int = 2048  # MiB of decoded images kept in memory, shared out among the loader processes; 0: none
    seed: int = 0
    split: str = "train"
    val_split: str = "val"
    val_every: int = 500
    log_every: int = 50  # a loss line (metrics.jsonl; printed when the console is not a terminal); 0: none
    save_every: int = 0  # keep the checkpoint of every N-th step as RUN/step-000500.pt; 0: none
    augment: bool = True
    pretrained: str | None = None
    pretrained_partial: bool = False  # load a --pretrained file that fits the trunk only in part
    on_error: str = "stop"
    trunk_style: str = "torchvision"  # efficientnet-b0: torchvision or lss (efficientnet-pytorch's numerics)
    # Per model (None: the model's default, or not a setting of the model; see ModelConfig):
    frustum: str | None = None  # lss: lss (its paper's pixels) or centres
    frames: str | None = None  # lss: laptnet (spec §6) or lss (the calibrated sensor alone)
    fusion: str | None = None  # laptnet-pp: add or concat
    nsweeps: int | None = None  # laptnet-pp, pointpillars: LiDAR sweeps per sample (spec §4's rule)
    min_distance: float | None = None  # laptnet-pp, pointpillars: points nearer the LiDAR dropped (m)
    max_points: int | None = None  # laptnet-pp, pointpillars: points kept per pillar
    point_features: str | None = None  # laptnet-pp, pointpillars: xyzit (the default) or xyzi; None: the default
    final_dim: tuple | None = None  # without --depth (lss, pointpillars): the network image size; default 128 x 352

    def __post_init__(self):
        self.classes = tuple(self.classes)
        self.downsample = tuple(int(d) for d in self.downsample)
        self.zbound = tuple(float(z) for z in self.zbound)
        if self.final_dim is not None:
            if len(tuple(self.final_dim)) != 2 or any(isinstance(v, bool) or not isinstance(v, int) or v < 16
                                                      for v in self.final_dim):
                raise LaptnetError(f"--final-dim: expected H W, whole numbers >= 16, got {self.final_dim!r}")
            self.final_dim = tuple(self.final_dim)
        if self.model not in MODELS:
            raise LaptnetError(f"--model: '{self.model}' is not one of {', '.join(MODELS)}")
        if self.encoder not in ENCODERS:
            raise LaptnetError(f"--encoder: '{self.encoder}' is not one of {', '.join(ENCODERS)}")
        if self.precision not in PRECISIONS:
            raise LaptnetError(f"--precision: '{self.precision}' is not one of {', '.join(PRECISIONS)}")
        from laptnet_cli.device import parse_device_name

        parse_device_name(self.device)  # auto, cpu, cuda or cuda:N
        if not isinstance(self.tensorboard, bool):
            raise LaptnetError(f"--tensorboard: must be true or false, got {self.tensorboard!r}")
        if not isinstance(self.pretrained_partial, bool):
            raise LaptnetError(f"--pretrained-partial: must be true or false, got {self.pretrained_partial!r}")
        if self.lr_schedule not in LR_SCHEDULES:
            raise LaptnetError(f"--lr-schedule: '{self.lr_schedule}' is not one of {', '.join(LR_SCHEDULES)}")
        if self.on_error not in ("stop", "skip"):
            raise LaptnetError(f"--on-error: '{self.on_error}' is not 'stop' or 'skip'")
        self._check_model_settings()
        for name in ("channels", "encoder_width", "decoder_width", "batch_size", "val_every", "accumulate"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise LaptnetError(f"--{name.replace('_', '-')}: must be a whole number >= 1, got {value!r}")
        for name in ("steps", "epochs", "workers", "log_every", "save_every", "threads", "image_cache", "ncams"):
            value = getattr(self, name)
            low = 0 if name in ("workers", "log_every", "save_every", "image_cache") else 1
            if value is not None and (isinstance(value, bool) or not isinstance(value, int) or value < low):
                raise LaptnetError(f"--{name.replace('_', '-')}: must be a whole number >= {low}, got {value!r}")
        if self.ncams is not None and self.model == "pointpillars":
            raise LaptnetError("--ncams: pointpillars reads no camera")
        if self.steps is not None and self.epochs is not None:
            raise LaptnetError("--steps and --epochs: give one of them, not both")
        self._check_loss()
        for name in ("lr", "weight_decay", "grad_clip"):
            value = getattr(self, name)
            if (
                not isinstance(value, (int, float))
                or not math.isfinite(value)
                or value < 0
                or (name == "lr" and value == 0)
            ):
                bound = "> 0" if name == "lr" else ">= 0"
                raise LaptnetError(f"--{name.replace('_', '-')}: must be a finite number {bound}, got {value!r}")
        if len(self.zbound) != 2 or not self.zbound[0] < self.zbound[1]:
            raise LaptnetError(f"--zbound: expected MIN MAX with MIN < MAX, got {list(self.zbound)}")
        if not self.classes:
            raise LaptnetError("--classes: at least one class is needed")
        if len(set(self.classes)) != len(self.classes):
            raise LaptnetError(f"--classes: duplicate class in {', '.join(self.classes)}")
        if not self.downsample or len(set(self.downsample)) != len(self.downsample):
            raise LaptnetError(f"--downsample: need distinct factors, got {list(self.downsample)}")
        if self.model == "lss" and self.downsample != (16,):
            raise LaptnetError(f"--downsample: the lss baseline runs at factor 16 only, got {list(self.downsample)}")

    def _check_loss(self) -> None:
        """--pos-weight (parsed: a number, "auto" or {class: w} naming known classes), --loss and its
        focal settings, --bias-init."""
        from laptnet_cli.train.loss import BIAS_INITS, DEFAULT_POS_WEIGHT, LOSSES, parse_pos_weight

        self.pos_weight = parse_pos_weight(self.pos_weight)
        if isinstance(self.pos_weight, dict):
            unknown = [c for c in self.pos_weight if c not in self.classes]
            if unknown:
                raise LaptnetError(f"--pos-weight: '{unknown[0]}' is not one of the trained --classes "
                                   f"({', '.join(self.classes)})")
        if self.loss not in LOSSES:
            raise LaptnetError(f"--loss: '{self.loss}' is not one of {', '.join(LOSSES)}")
        if self.loss == "focal" and self.pos_weight != DEFAULT_POS_WEIGHT:
            raise LaptnetError("--pos-weight: a setting of --loss bce; the focal loss balances classes with "
                               "--focal-alpha")
        for name, high in (("focal_gamma", math.inf), ("focal_alpha", 1.0)):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not 0 <= value <= high:
                bound = ">= 0" if high == math.inf else "in [0, 1]"
                raise LaptnetError(f"--{name.replace('_', '-')}: must be a number {bound}, got {value!r}")
        if self.bias_init not in BIAS_INITS:
            raise LaptnetError(f"--bias-init: '{self.bias_init}' is not one of {', '.join(BIAS_INITS)}")

    def _check_model_settings(self) -> None:
        """The per-model options: known values, and given only to a model that has them."""
        if self.frustum is not None and self.frustum not in FRUSTUMS:
            raise LaptnetError(f"--frustum: '{self.frustum}' is not one of {', '.join(FRUSTUMS)}")
        if self.frames is not None and self.frames not in FRAMES_CHOICES:
            raise LaptnetError(f"--frames: '{self.frames}' is not one of {', '.join(FRAMES_CHOICES)}")
        if self.trunk_style not in TRUNK_STYLES:
            raise LaptnetError(f"--trunk-style: '{self.trunk_style}' is not one of {', '.join(TRUNK_STYLES)}")
        if self.trunk_style == "lss" and (self.encoder != "efficientnet-b0" or self.model == "pointpillars"):
            raise LaptnetError("--trunk-style: lss is an efficientnet-b0 camera trunk (--encoder efficientnet-b0, "
                               "a camera model)")
        if self.fusion is not None and self.fusion not in FUSIONS:
            raise LaptnetError(f"--fusion: '{self.fusion}' is not one of {', '.join(FUSIONS)}")
        for name, (models, _) in MODEL_SETTINGS.items():
            if getattr(self, name) is not None and self.model not in models:
                raise LaptnetError(f"--{name.replace('_', '-')}: a setting of --model {' or '.join(models)}, not of "
                                   f"--model {self.model}")
        for name in ("nsweeps", "max_points"):
            value = getattr(self, name)
            if value is not None and (isinstance(value, bool) or not isinstance(value, int) or value < 1):
                raise LaptnetError(f"--{name.replace('_', '-')}: must be a whole number >= 1, got {value!r}")
        if self.point_features is not None and self.point_features not in POINT_FEATURE_CHOICES:
            raise LaptnetError(f"--point-features: '{self.point_features}' is not one of "
                               f"{', '.join(POINT_FEATURE_CHOICES)}")
        if self.min_distance is not None and (isinstance(self.min_distance, bool) or not isinstance(
                self.min_distance, (int, float)) or not math.isfinite(self.min_distance) or self.min_distance < 0):
            raise LaptnetError(f"--min-distance: must be a finite number >= 0, got {self.min_distance!r}")
        if self.pretrained and self.model == "pointpillars":
            raise LaptnetError("--pretrained: pointpillars has no camera trunk to load weights into")

    def to_dict(self) -> dict:
        data = asdict(self)
        data["classes"], data["downsample"], data["zbound"] = (
            list(self.classes),
            list(self.downsample),
            list(self.zbound),
        )
        data["final_dim"] = list(self.final_dim) if self.final_dim is not None else None
        data["pos_weight"] = dict(self.pos_weight) if isinstance(self.pos_weight, dict) else self.pos_weight
        return data

    @classmethod
    def from_dict(cls, data: dict) -> TrainConfig:
        """A saved config; keys this version does not know are left out (forward-compatible)."""
        known = {f.name for f in fields(cls)}
        return cls(**{k: v for k, v in data.items() if k in known})


#: TrainConfig's fields that name a file: relative in a --config file, relative to the file's folder.
PATH_FIELDS = ("pretrained",)


def read_config_file(path) -> dict:
    """The keys of a TOML file as TrainConfig field names; LaptnetError naming the file and key."""
    from laptnet_cli.experiment import file_relative, read_toml

    path = Path(path)
    data = read_toml(path)
    known = {f.name for f in fields(TrainConfig)}
    out = {}
    for key, value in data.items():
        name = key.replace("-", "_")
        name = "classes" if name == "class" else name
        if name not in known:
            raise LaptnetError(f"{path}: unknown key '{key}' (known: {', '.join(sorted(known))})")
        out[name] = file_relative(value, path, key) if name in PATH_FIELDS else value
    return out


def build_config(flags: dict, config_file=None) -> TrainConfig:
    """Defaults, then the file's keys, then the flags that were given (``None`` = not given)."""
    values = read_config_file(config_file) if config_file else {}
    values.update({k: v for k, v in flags.items() if v is not None})
    return TrainConfig(**values)


# --- the model --------------------------------------------------------------------------------------
def model_config(cfg: TrainConfig, grid, n_classes: int):
    from laptnet_cli.model import ModelConfig, ModelError

    try:
        return ModelConfig(
            model=cfg.model,
            encoder=cfg.encoder,
            channels=cfg.channels,
            factors=tuple(cfg.downsample),
            encoder_base_width=cfg.encoder_width,
            decoder_width=cfg.decoder_width,
            n_classes=n_classes,
            xbound=tuple(grid.xbound),
            ybound=tuple(grid.ybound),
            zbound=tuple(cfg.zbound),
            frustum=cfg.frustum,
            frames=cfg.frames,
            trunk_style=cfg.trunk_style,
            fusion=cfg.fusion,
            nsweeps=cfg.nsweeps,
            min_distance=cfg.min_distance,
            max_points=cfg.max_points,
            point_features=cfg.point_features,
        )
    except ModelError as exc:
        raise LaptnetError(f"model: {exc}") from None
