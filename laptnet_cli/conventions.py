"""The conventions shared by every stage: grid, camera order, classes (spec §2, §3, §4).

This is the one place these live; stages import them, none keeps its own copy of a default.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from laptnet_cli.errors import LaptnetError, did_you_mean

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
#: The point models' per-point features (``point_features``), the columns of a sample's points in order:
#: x, y, z in the grid frame (metres), the intensity as in the file, and with ``xyzit`` each sweep's time
#: lag (seconds, the devkit's ``from_file_multisweep``: 0 for the key frame, positive for older sweeps;
#: mmdet3d's and BEVFusion's fifth point feature). A model config written before the setting has ``xyzi``.
POINT_FEATURE_COLUMNS = {"xyzi": ("x", "y", "z", "intensity"), "xyzit": ("x", "y", "z", "intensity", "time_lag")}
POINT_FEATURE_CHOICES = tuple(POINT_FEATURE_COLUMNS)
#: Each model's own settings, the models that have it and its default (None elsewhere):
#: LSS's frustum pixels, LAPT-PP's fusion, the point models' LiDAR sweeps, pillar cap and point features.
MODEL_SETTINGS = {
    "frustum": (("lss",), "lss"),
    "frames": (("lss",), "laptnet"),
    "fusion": (("laptnet-pp",), "add"),
    "nsweeps": (("laptnet-pp", "pointpillars"), 1),
    "min_distance": (("laptnet-pp", "pointpillars"), 0.0),
    "max_points": (("laptnet-pp", "pointpillars"), 32),
    "point_features": (("laptnet-pp", "pointpillars"), "xyzit"),
}

#: Box classes: name -> nuScenes category prefix (spec §3).
BOX_CLASSES = {
    "vehicle": "vehicle.",
    "human": "human.",
    "movable_object": "movable_object.",
}
#: The nuScenes detection classes (spec §3): category name -> detection class, the devkit's
#: ``category_to_detection_name`` table (nuscenes/eval/detection/utils.py) written out here so that
#: no stage imports the devkit. Exact names: a category not listed (e.g.
#: ``human.pedestrian.stroller``, ``vehicle.emergency.police``) is in no detection class.
DETECTION_CATEGORIES = {
    "movable_object.barrier": "barrier",
    "vehicle.bicycle": "bicycle",
    "vehicle.bus.bendy": "bus",
    "vehicle.bus.rigid": "bus",
    "vehicle.car": "car",
    "vehicle.construction": "construction_vehicle",
    "vehicle.motorcycle": "motorcycle",
    "human.pedestrian.adult": "pedestrian",
    "human.pedestrian.child": "pedestrian",
    "human.pedestrian.construction_worker": "pedestrian",
    "human.pedestrian.police_officer": "pedestrian",
    "movable_object.trafficcone": "traffic_cone",
    "vehicle.trailer": "trailer",
    "vehicle.truck": "truck",
}
DETECTION_CLASSES = ("car", "truck", "bus", "trailer", "construction_vehicle", "pedestrian", "motorcycle", "bicycle",
                     "traffic_cone", "barrier")


def is_box_class(name: str, definition: dict | None = None) -> bool:
    """Whether a class is made of box categories (spec §3): the one test of it (which classes get
    visibility columns, and so the ignore mask of ``--min-visibility``). ``definition``: what the
    class is made of, when known (a GT manifest's ``class_definitions`` entry, ``{"kind": "box" |
    "map", ...}``); else decided by its name."""
    if isinstance(definition, dict) and "kind" in definition:
        return definition["kind"] == "box"
    return name in BOX_CLASSES or name in DETECTION_CLASSES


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
#: Map line layers (records with a ``line_token``), rasterised as lines of ``--line-width``.
MAP_LINE_LAYERS = ("road_divider", "lane_divider")
#: Named unions known without ``NAME=A+B``: ``divider`` is both line layers.
BUILTIN_UNIONS = {"divider": ("road_divider", "lane_divider")}
#: ``--classes PRESET``: BEVFusion's six map classes with its mappings (its nuScenes map evaluation).
CLASS_PRESETS = {
    "bevfusion": ("drivable_area=road_segment+lane", "ped_crossing", "walkway", "stop_line", "carpark_area", "divider"),
}
DEFAULT_CLASSES = ("vehicle", "human", "movable_object", "drivable_area", "walkway")
DEFAULT_LINE_WIDTH = 1.0  # metres: about the devkit's 2 px lines at 0.5 m cells
#: Heights kept by the lift, metres in the grid frame (``--zbound`` of train and coverage).
DEFAULT_ZBOUND = (-10.0, 10.0)
#: How gen-gt draws the grids (``--raster-rule``): the cell-centre rule of spec §2, or the field's labels.
RASTER_RULES = ("exact", "field")


def box_class_categories(name: str) -> list[str]:
    """What box class ``name`` is made of, as the manifest writes it: ``["vehicle.*"]`` for a prefix
    class, the category names of a detection class."""
    if name in BOX_CLASSES:
        return [BOX_CLASSES[name] + "*"]
    return [c for c, d in DETECTION_CATEGORIES.items() if d == name]


def category_matches(category: str, patterns) -> bool:
    """Whether a box of ``category`` is in a box class made of ``patterns`` (its definition's
    ``categories``: exact names, or ``prefix.*``)."""
    return any(category == p or (p.endswith("*") and category.startswith(p[:-1])) for p in patterns)


def _part_kind(part: str) -> str | None:
    """``box`` or ``map`` for a class name that can be a union's part (None: unknown)."""
    if part in BOX_CLASSES or part in DETECTION_CLASSES:
        return "box"
    if part in MAP_POLYGON_LAYERS or part in MAP_LINE_LAYERS or part in BUILTIN_UNIONS:
        return "map"
    return None


def _known() -> str:
    return ", ".join(_known_names())


def _known_names() -> list:
    return (list(BOX_CLASSES) + list(DETECTION_CLASSES) + list(MAP_POLYGON_LAYERS) + list(MAP_LINE_LAYERS)
            + list(BUILTIN_UNIONS))


def _close_class(name: str) -> str:
    """``"; did you mean 'vehicle'?"`` for a mistyped class (``vehical``), else ""."""
    return did_you_mean(name, [*_known_names(), *CLASS_PRESETS])


def class_definitions(classes) -> dict:
    """Parse ``--classes`` items into ``{name: definition}`` (insertion order = class order).

    An item is a class name (box class, detection class, map polygon or line layer, ``divider``), a
    union ``NAME=A+B+...`` of such classes of one kind, or a preset (``bevfusion``). A definition is
    ``{"kind": "box", "categories": [...]}`` (``vehicle.*`` for a prefix class) or ``{"kind": "map",
    "layers": [...]}``: what the manifest's ``class_definitions`` holds (spec §3).
    """
    items = []
    for item in classes:
        items.extend(CLASS_PRESETS.get(item, (item,)))
    if not items:
        raise LaptnetError("--classes: at least one class is needed")
    out: dict = {}
    for item in items:
        name, sep, rhs = item.partition("=")
        name = name.strip()
        parts = [p.strip() for p in rhs.split("+")] if sep else [name]
        if sep and (not name or "+" in name or not rhs.strip()):
            raise LaptnetError(f"--classes: expected NAME=A+B+..., got '{item}'")
        if name in CLASS_PRESETS:
            raise LaptnetError(f"--classes: '{name}' is a preset, not a class name")
        kinds = set()
        for part in parts:
            kind = _part_kind(part)
            if kind is None:
                raise LaptnetError(f"--classes: unknown class or map layer '{part}'{_close_class(part)} in '{item}' "
                                   f"(known: {_known()}; presets: {', '.join(CLASS_PRESETS)})")
            kinds.add(kind)
        if len(kinds) > 1:
            raise LaptnetError(f"--classes: '{item}' mixes box classes and map layers; a union is of one kind")
        if name in out:
            raise LaptnetError(f"--classes: duplicate class '{name}'")
        if kinds == {"box"}:
            cats = [c for p in parts for c in box_class_categories(p)]
            out[name] = {"kind": "box", "categories": list(dict.fromkeys(cats))}
        else:
            layers = [layer for p in parts for layer in BUILTIN_UNIONS.get(p, (p,))]
            out[name] = {"kind": "map", "layers": list(dict.fromkeys(layers))}
    return out


def validate_classes(classes) -> tuple[str, ...]:
    """Check ``--classes`` items (:func:`class_definitions`) and return the class names."""
    return tuple(class_definitions(classes))


def check_class_definitions(definitions, classes, source: str) -> None:
    """LaptnetError unless ``definitions`` (a manifest's ``class_definitions``) defines exactly
    ``classes``, each by known layers or categories (what verify checks of a GT manifest)."""
    if not isinstance(definitions, dict):
        raise LaptnetError(f"{source}: key 'class_definitions' must be an object, got {type(definitions).__name__}")
    if list(definitions) != list(classes):
        raise LaptnetError(f"{source}: 'class_definitions' defines {list(definitions)}, but 'classes' is "
                           f"{list(classes)}")
    for name, d in definitions.items():
        kind = d.get("kind") if isinstance(d, dict) else None
        key = {"box": "categories", "map": "layers"}.get(kind)
        members = d.get(key) if key else None
        if key is None or not isinstance(members, list) or not members or \
                not all(isinstance(m, str) and m for m in members):
            raise LaptnetError(f"{source}: class_definitions['{name}'] must be {{'kind': 'box', 'categories': [...]}} "
                               f"or {{'kind': 'map', 'layers': [...]}}, got {d!r}")
        if kind == "map":
            bad = [m for m in members if m not in MAP_POLYGON_LAYERS and m not in MAP_LINE_LAYERS]
            if bad:
                raise LaptnetError(f"{source}: class_definitions['{name}'] names unknown map layer(s) {bad}")
        else:
            bad = [m for m in members if not (m.endswith(".*") and m[:-1] in BOX_CLASSES.values())
                   and m not in DETECTION_CATEGORIES]
            if bad:
                raise LaptnetError(f"{source}: class_definitions['{name}'] names unknown categories {bad}")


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
