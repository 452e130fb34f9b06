"""LAPTNet: camera features placed in the BEV grid at their LiDAR depth (Diaz-Zapata et al.).

    images ─► encoder ─► {d: features (B*N, C, h_d, w_d)}
    depth_d ─► lidar lift ─► kept cells, BEV cells ─► gather + sum-pool ─► (B, C, H, W) per d
    sum over d ─► BEV decoder ─► logits (B, n_classes, H, W)

Also the model config that goes into checkpoints (:class:`ModelConfig`) and :func:`build_model`.
"""

from __future__ import annotations

import inspect
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, fields

import torch
from torch import Tensor, nn

from laptnet_cli.conventions import (
    DEFAULT_CLASSES,
    FRAMES_CHOICES,
    MODEL_NAMES,
    MODEL_READS,
    MODEL_SETTINGS,
    POINT_FEATURE_CHOICES,
    TRUNK_STYLES,
    GridConfig,
)
from laptnet_cli.model.bev_pool import POOL_METHODS, splat
from laptnet_cli.model.decoder import BevDecoder
from laptnet_cli.model.encoder import ENCODER_FACTORS, ENCODER_NAMES, CameraEncoder, ModelError
from laptnet_cli.model.laptnet_pp import FUSIONS, LAPTNetPP, PointPillarsNet
from laptnet_cli.model.lift import (
    DEFAULT_DEPTH_BINS,
    DEFAULT_ZBOUND,
    FRUSTUM_PIXELS,
    lidar_lift_indices,
    num_depth_bins,
)
from laptnet_cli.model.lss import FACTOR as LSS_FACTOR
from laptnet_cli.model.lss import LSS

#: LiDAR-point settings of the point models and their defaults (spec §4's sweep rule; PointPillars' N = 32;
#: the per-point features of a new config, xyzit).
POINT_DEFAULTS = {name: MODEL_SETTINGS[name][1] for name in ("nsweeps", "min_distance", "max_points",
                                                             "point_features")}
#: What a point model's config written before ``point_features`` existed read: x, y, z, intensity.
LEGACY_POINT_FEATURES = "xyzi"


class LAPTNet(nn.Module):
    """forward(images (B, N, 3, fH, fW), depth {d: (B, N, fH/d, fW/d)} pooled LiDAR depth,
    inv_intrinsics (B, N, 3, 3) = inv(K'), grid_from_cam (B, N, 4, 4), bev_aug (B, 4, 4) or None)
    -> logits (B, n_classes, H, W), float32."""

    reads = ("images", "depth")  # what the model takes of a batch (laptnet_cli.batches.forward.forward)

    def __init__(
        self,
        *,
        n_classes: int,
        xbound: Sequence[float],
        ybound: Sequence[float],
        zbound: Sequence[float],
        encoder: str,
        channels: int,
        factors: Sequence[int],
        decoder_width: int,
        encoder_base_width: int,
        head_channels: int | None,
        pool: str,
        trunk_style: str,
    ):
        """The fields of :class:`ModelConfig` of the same names (the defaults live there alone; build with
        :func:`build_model`)."""
        super().__init__()
        self.xbound, self.ybound, self.zbound = tuple(xbound), tuple(ybound), tuple(zbound)
        self.factors, self.C, self.pool = tuple(factors), channels, pool
        self.encoder = CameraEncoder(encoder, channels, self.factors, encoder_base_width, head_channels, trunk_style)
        self.decoder = BevDecoder(channels, n_classes, decoder_width)

    def forward(self, *inputs: Tensor) -> Tensor:
        """The inputs of :meth:`camera_bev` (the class docstring) -> logits (B, n_classes, H, W)."""
        return self.decoder(self.camera_bev(*inputs)).float()  # (B, C, H, W) -> (B, n_classes, H, W)

    def camera_bev(
        self,
        images: Tensor,
        depth: Mapping[int, Tensor],
        inv_intrinsics: Tensor,
        grid_from_cam: Tensor,
        bev_aug: Tensor | None = None,
    ) -> Tensor:
        """The lifted and sum-pooled camera features, before the decoder: (B, C, H, W)."""
        B, N = images.shape[:2]
        features = self.encoder(images.flatten(0, 1))  # {d: (B*N, C, fH/d, fW/d)}
        values, bev_index = [], []
        for d in self.factors:
            h, w = features[d].shape[-2:]
            if d not in depth or tuple(depth[d].shape) != (B, N, h, w):
                got = tuple(depth[d].shape) if d in depth else "nothing"
                raise ValueError(f"depth[{d}]: expected shape {(B, N, h, w)}, got {got}")
            lift = lidar_lift_indices(
                depth[d], inv_intrinsics, grid_from_cam, d, self.xbound, self.ybound, self.zbound, bev_aug
            )
            cells = features[d].permute(0, 2, 3, 1).reshape(B * N * h * w, self.C)  # (B*N*h*w, C)
            values.append(cells[lift.feature_index])  # (P_d, C)
            bev_index.append(lift.bev_index)  # (P_d,)
        # Multi-scale: the factors' points pooled together, i.e. the sum of their BEV maps.
        return splat(torch.cat(values), torch.cat(bev_index), (B, lift.H, lift.W), self.pool)  # (B, C, H, W)


@dataclass(frozen=True)
class ModelConfig:
    """Everything that fixes a model's architecture and geometry; stored in checkpoints.

    model: one of MODEL_NAMES; encoder: ``efficientnet-b0`` or ``resnet18``; channels: C of
    the lifted features (and of the pillar features); factors: LAPTNet's depth factors (LSS: 16
    only); decoder_width and encoder_base_width: ResNet base widths (64 = the papers'; smaller
    for CPU demos); head_channels: the encoder head width (None: 512, or 8 x base width for
    resnet18); depth_bins: LSS's (min, max, step); pool: ``index_add``, ``scatter_add`` or
    ``cumsum`` (same sums, a speed choice only); trunk_style: the camera trunk's numerics and
    names, ``torchvision`` or ``lss`` (efficientnet-pytorch's EfficientNet-B0 as Lift-Splat-Shoot
    runs it; efficientnet-b0 only).

    Per model (None where the model has no such setting; None given means the default):
    frustum (lss): ``lss`` (its paper's linspace pixels, the default) or ``centres``;
    frames (lss): ``laptnet`` (spec §6's grid_from_cam, the default) or ``lss`` (the calibrated
    sensor alone: LSS's ego frame at LiDAR time; a model imported from LSS's train.py has it);
    fusion (laptnet-pp): ``add`` (the default) or ``concat``; nsweeps, min_distance, max_points
    (laptnet-pp, pointpillars): the LiDAR sweeps the points come from (spec §4's rule) and the
    points kept per pillar; point_features (laptnet-pp, pointpillars): ``xyzit`` (x, y, z, intensity and
    the sweep's time lag, the default of a new config) or ``xyzi`` (what a config written before the
    setting has); POINT_DEFAULTS.
    """

    model: str = "laptnet"
    encoder: str = "efficientnet-b0"
    n_classes: int = len(DEFAULT_CLASSES)
    channels: int = 64
    factors: tuple[int, ...] = (16,)
    decoder_width: int = 64
    encoder_base_width: int = 64
    head_channels: int | None = None
    depth_bins: tuple[float, float, float] = DEFAULT_DEPTH_BINS
    xbound: tuple[float, float, float] = GridConfig().xbound
    ybound: tuple[float, float, float] = GridConfig().ybound
    zbound: tuple[float, float] = DEFAULT_ZBOUND
    pool: str = "index_add"
    trunk_style: str = "torchvision"
    frustum: str | None = None
    frames: str | None = None
    fusion: str | None = None
    nsweeps: int | None = None
    min_distance: float | None = None
    max_points: int | None = None
    point_features: str | None = None

    def __post_init__(self):
        self._resolve_model_settings()
        for name in ("factors", "depth_bins", "xbound", "ybound", "zbound"):
            object.__setattr__(self, name, tuple(getattr(self, name)))
        object.__setattr__(self, "factors", tuple(int(f) for f in self.factors))
        if self.encoder not in ENCODER_NAMES:
            raise ModelError(f"encoder: expected one of {', '.join(ENCODER_NAMES)}, got '{self.encoder}'")
        if self.trunk_style not in TRUNK_STYLES:
            raise ModelError(f"trunk_style: expected one of {', '.join(TRUNK_STYLES)}, got '{self.trunk_style}'")
        if self.trunk_style == "lss" and (self.encoder != "efficientnet-b0" or self.model == "pointpillars"):
            raise ModelError(f"trunk_style: 'lss' is an efficientnet-b0 camera trunk; {self.model} with "
                             f"{self.encoder} has none")
        if self.pool not in POOL_METHODS:
            raise ModelError(f"pool: expected one of {', '.join(POOL_METHODS)}, got '{self.pool}'")
        if not self.factors or len(set(self.factors)) != len(self.factors):
            raise ModelError(f"factors: expected distinct factors, got {self.factors}")
        if any(f not in ENCODER_FACTORS for f in self.factors):
            raise ModelError(f"factors: expected a subset of {ENCODER_FACTORS}, got {self.factors}")
        if self.model == "lss" and self.factors != (LSS_FACTOR,):
            raise ModelError(f"factors: lss is single-scale ({LSS_FACTOR}), got {self.factors}")
        for name in ("n_classes", "channels", "decoder_width", "encoder_base_width"):
            if int(getattr(self, name)) < 1:
                raise ModelError(f"{name}: expected >= 1, got {getattr(self, name)}")
        try:
            grid = GridConfig(self.xbound, self.ybound)
        except Exception as exc:  # LaptnetError with the option's name
            raise ModelError(str(exc)) from exc
        if grid.H % 8 or grid.W % 8:
            raise ModelError(f"grid: the BEV decoder needs H and W divisible by 8, got {grid.H}x{grid.W}")
        if len(self.zbound) < 2 or not self.zbound[0] < self.zbound[1]:
            raise ModelError(f"zbound: expected MIN < MAX, got {self.zbound}")
        try:
            num_depth_bins(self.depth_bins)
        except ValueError as exc:
            raise ModelError(str(exc)) from exc

    def _resolve_model_settings(self) -> None:
        """Each model's own settings: defaults filled in, refused on a model that has no such setting."""
        if self.model not in MODEL_NAMES:
            raise ModelError(f"model: expected one of {', '.join(MODEL_NAMES)}, got '{self.model}'")
        for name, (models, default) in MODEL_SETTINGS.items():
            value = getattr(self, name)
            if self.model not in models and value is not None:
                raise ModelError(f"{name}: a setting of {' and '.join(models)} only, not of {self.model}")
            if self.model in models and value is None:
                object.__setattr__(self, name, default)
        if self.frustum is not None and self.frustum not in FRUSTUM_PIXELS:
            raise ModelError(f"frustum: expected one of {', '.join(FRUSTUM_PIXELS)}, got '{self.frustum}'")
        if self.frames is not None and self.frames not in FRAMES_CHOICES:
            raise ModelError(f"frames: expected one of {', '.join(FRAMES_CHOICES)}, got '{self.frames}'")
        if self.fusion is not None and self.fusion not in FUSIONS:
            raise ModelError(f"fusion: expected one of {', '.join(FUSIONS)}, got '{self.fusion}'")
        if self.nsweeps is not None:
            object.__setattr__(self, "nsweeps", int(self.nsweeps))
            object.__setattr__(self, "max_points", int(self.max_points))
            object.__setattr__(self, "min_distance", float(self.min_distance))
            if self.nsweeps < 1 or self.max_points < 1 or not self.min_distance >= 0:
                raise ModelError(f"lidar: need nsweeps >= 1, max_points >= 1 and min_distance >= 0, got "
                                 f"{self.nsweeps}, {self.max_points}, {self.min_distance}")
        if self.point_features is not None and self.point_features not in POINT_FEATURE_CHOICES:
            raise ModelError(f"point_features: expected one of {', '.join(POINT_FEATURE_CHOICES)}, got "
                             f"'{self.point_features}'")

    @property
    def reads(self) -> tuple:
        """What the model takes of a batch (MODEL_READS)."""
        return MODEL_READS[self.model]

    @property
    def lidar(self) -> dict | None:
        """The point models' LiDAR settings (nsweeps, min_distance, max_points, point_features); None for the
        others. What the reader is given: the points it builds."""
        return {name: getattr(self, name) for name in POINT_DEFAULTS} if self.nsweeps is not None else None

    def to_dict(self) -> dict:
        return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self).items()}

    @classmethod
    def from_dict(cls, data: Mapping) -> ModelConfig:
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ModelError(f"model config: unknown keys {', '.join(unknown)}")
        data = dict(data)
        if data.get("model") == "lss" and "frustum" not in data:
            data["frustum"] = "centres"  # written before --frustum existed: LSS then sampled the cell centres
        if data.get("model") in MODEL_SETTINGS["point_features"][0] and "point_features" not in data:
            data["point_features"] = LEGACY_POINT_FEATURES  # written before --point-features: x, y, z, intensity
        return cls(**data)


def build_model(config: ModelConfig) -> nn.Module:
    """The model a config describes (fresh weights). Each constructor takes the config's fields of its
    own parameters' names: the one list of what a model is built from is its signature."""
    if config.model == "lss":
        return LSS(**_fields_for(LSS, config))
    if config.model == "pointpillars":
        return PointPillarsNet(**_fields_for(PointPillarsNet, config))
    camera = LAPTNet(**_fields_for(LAPTNet, config))
    if config.model == "laptnet-pp":
        return LAPTNetPP(camera=camera, **_fields_for(LAPTNetPP, config))
    return camera


def _fields_for(cls: type, config: ModelConfig) -> dict:
    """``{name: config.name}`` for each parameter of ``cls``'s constructor that is a field of ModelConfig."""
    names = {f.name for f in fields(config)}
    return {name: getattr(config, name) for name in inspect.signature(cls.__init__).parameters if name in names}
