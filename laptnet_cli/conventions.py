"""The conventions shared by every stage: grid, camera order, classes (spec §2, §3, §4).

This is the one place these live; stages import them, none keeps its own copy of a default.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from laptnet_cli.errors import LaptnetError

#: The six cameras of the nuScenes rig, in the order rows and tensors use (spec §4).
CAMERA_CHANNELS = (
    "CAM_FRONT_LEFT",
    "CAM_FRONT",
    "CAM_FRONT_RIGHT",
    "CAM_BACK_LEFT",
    "CAM_BACK",
    "CAM_BACK_RIGHT",
)
LIDAR_CHANNEL = "LIDAR_TOP"

#: The models (spec §7) and what each takes of a batch: camera images, pooled depth maps, LiDAR
#: points in the grid frame. The loaders read only these (pointpillars reads no image at all).
MODEL_READS = {
    "laptnet": ("images", "depth"),
    "lss": ("images",),
    "laptnet-pp": ("images", "depth", "points"),
    "pointpillars": ("points",),
}
MODEL_NAMES = tuple(MODEL_READS)
#: The values of the per-model choices: LSS's frustum pixels (its paper's linspace, or the
#: feature-cell centres) and LAPT-PP's fusion of the camera and pillar maps.
FRUSTUM_CHOICES = ("lss", "centres")
#: The camera trunk's numerics and parameter names (the ``trunk_style`` of a model config):
#: torchvision's EfficientNet-B0 / ResNet-18, or efficientnet-pytorch's EfficientNet-B0 as
#: Lift-Splat-Shoot runs it (static TF padding, BN eps 1e-3; what an imported LSS model needs).
TRUNK_STYLES = ("torchvision", "lss")
#: How the cameras are placed in the grid frame (the ``frames`` of an LSS model): spec §6's
#: grid_from_cam (camera-time ego pose, the grid's heading-only frame), or LSS's own: the
#: calibrated sensor alone, i.e. the ego frame at LiDAR time (what LSS's released models were trained with).
FRAMES_CHOICES = ("laptnet", "lss")
FUSION_CHOICES = ("add", "concat")
#: Each model's own settings, the models that have it and its default (None elsewhere):
#: LSS's frustum pixels, LAPT-PP's fusion, the point models' LiDAR sweeps and pillar cap.
MODEL_SETTINGS = {
    "frustum": (("lss",), "lss"),
    "frames": (("lss",), "laptnet"),
    "fusion": (("laptnet-pp",), "add"),
    "nsweeps": (("laptnet-pp", "pointpillars"), 1),
    "min_distance": (("laptnet-pp", "pointpillars"), 0.0),
    "max_points": (("laptnet-pp", "pointpillars"), 32),
}

#: Box classes: name -> nuScenes category prefix (spec §3).
BOX_CLASSES = {
    "vehicle": "vehicle.",
    "human": "human.",
    "movable_object": "movable_object.",
}


def is_box_class(name: str, definition: dict | None = None) -> bool:
    """Whether a class is made of box categories (spec §3): the one test of it (which classes get
    visibility columns, and so the ignore mask of ``--min-visibility``). ``definition``: what the
    class is made of, when known (a GT manifest's ``class_definitions`` entry, ``{"kind": "box" |
    "map", ...}``); else decided by its name."""
    if isinstance(definition, dict) and "kind" in definition:
        return definition["kind"] == "box"
    return name in BOX_CLASSES


#: Map polygon layers of the map expansion (any of them is a valid map class).
MAP_POLYGON_LAYERS = (
    "drivable_area",
    "road_segment",
    "road_block",
    "lane",
    "ped_crossing",
    "walkway",
    "stop_line",
    "carpark_area",
)
DEFAULT_CLASSES = ("vehicle", "human", "movable_object", "drivable_area", "walkway")
#: Heights kept by the lift, metres in the grid frame (``--zbound`` of train and coverage).
DEFAULT_ZBOUND = (-10.0, 10.0)
#: How gen-gt draws the grids (``--raster-rule``): the cell-centre rule of spec §2, or the field's labels.
RASTER_RULES = ("exact", "field")


def validate_classes(classes) -> tuple[str, ...]:
    """Check class names (box classes or map polygon layers); duplicates are an error."""
    classes = tuple(classes)
    if not classes:
        raise LaptnetError("--classes: at least one class is needed")
    for name in classes:
        if name not in BOX_CLASSES and name not in MAP_POLYGON_LAYERS:
            known = ", ".join(list(BOX_CLASSES) + list(MAP_POLYGON_LAYERS))
            raise LaptnetError(f"--classes: unknown class or map layer '{name}' (known: {known})")
    if len(set(classes)) != len(classes):
        raise LaptnetError(f"--classes: duplicate class in {', '.join(classes)}")
    return classes


@dataclass(frozen=True)
class GridConfig:
    """The BEV grid (spec §2): cell (i, j) covers x in [xmin+i*dx, xmin+(i+1)*dx), y likewise.

    i (first array axis) grows forward along the ego heading, j grows to the left.
    """

    xbound: tuple[float, float, float] = (-50.0, 50.0, 0.5)
    ybound: tuple[float, float, float] = (-50.0, 50.0, 0.5)

    def __post_init__(self):
        for name in ("xbound", "ybound"):
            object.__setattr__(self, name, _checked_bound(f"--{name}", getattr(self, name)))

    @property
    def H(self) -> int:  # the spec's name (pep8-naming ignore-names)
        return int(round((self.xbound[1] - self.xbound[0]) / self.xbound[2]))

    @property
    def W(self) -> int:
        return int(round((self.ybound[1] - self.ybound[0]) / self.ybound[2]))

    def cell_centres(self):
        """Cell-centre coordinates ``(xs (H,), ys (W,))`` in the grid frame, float64 (spec §2):
        ``xs[i] = xmin + (i + 0.5) * dx``, ``ys[j] = ymin + (j + 0.5) * dy``."""
        import numpy as np

        (x0, _, dx), (y0, _, dy) = self.xbound, self.ybound
        return x0 + (np.arange(self.H) + 0.5) * dx, y0 + (np.arange(self.W) + 0.5) * dy

    def to_dict(self) -> dict:
        return {"xbound": list(self.xbound), "ybound": list(self.ybound), "H": self.H, "W": self.W}

    @classmethod
    def from_dict(cls, data, source: str = "grid") -> GridConfig:
        """Inverse of :meth:`to_dict`; errors name ``source`` (e.g. the manifest file) and the key."""
        if not isinstance(data, dict):
            raise LaptnetError(f"{source}: key 'grid' must be an object, got {type(data).__name__}")
        bounds = []
        for name in ("xbound", "ybound"):
            if name not in data:
                raise LaptnetError(f"{source}: key 'grid.{name}' is missing")
            bounds.append(_checked_bound(f"{source}: key 'grid.{name}'", data[name]))
        return cls(*bounds)


def _checked_bound(label: str, value) -> tuple[float, float, float]:
    """``(MIN, MAX, STEP)`` as floats, a whole number of cells; errors start with ``label``."""
    try:
        bound = tuple(float(v) for v in value)
    except (TypeError, ValueError):
        raise LaptnetError(f"{label}: expected three numbers MIN MAX STEP, got {value!r}") from None
    if len(bound) != 3:
        raise LaptnetError(f"{label}: expected three numbers MIN MAX STEP, got {bound}")
    lo, hi, step = bound
    if not (math.isfinite(lo) and math.isfinite(hi) and math.isfinite(step)):
        raise LaptnetError(f"{label}: values must be finite, got {bound}")
    if step <= 0 or hi <= lo:
        raise LaptnetError(f"{label}: need MIN < MAX and STEP > 0, got {bound}")
    cells = (hi - lo) / step
    if abs(cells - round(cells)) > 1e-6:
        raise LaptnetError(f"{label}: (MAX - MIN) / STEP must be a whole number, got {cells:g}")
    return bound
