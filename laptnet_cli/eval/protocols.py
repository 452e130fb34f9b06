"""The field's evaluation protocols beside laptnet's own (spec §5 row keys): visibility as an ignore mask
(``--min-visibility K``, CVT's and simple_bev's convention) and camera dropout (``--drop-cameras``).

Each value of either option gives its own rows, keyed ``"min_visibility": K`` and ``"dropped_cameras":
[...]``. The mask: for a box class, the cells that its label sets but whose highest visibility level (the
GT's ``visibility_<class>`` column, spec §3) is below K are left out of intersection and union, for the
prediction and the label alike; map classes are never masked; K = 0 masks nothing.
"""

from __future__ import annotations

from laptnet_cli.errors import LaptnetError

#: The visibility levels of nuScenes (an empty token counts 0): K = 0 masks nothing, K = 4 keeps only v80-100.
MAX_LEVEL = 4
#: The word of ``--drop-cameras`` for "no camera dropped" (the baseline rows beside dropped ones).
NONE_WORD = "none"


def parse_min_visibility(values, option: str = "--min-visibility") -> list:
    """``--min-visibility`` values (repeatable) -> distinct whole numbers 0-4 in the given order; none -> [0]."""
    values = [0] if values is None or len(values) == 0 else list(values)
    out = []
    for v in values:
        try:
            k = int(str(v).strip())
        except ValueError:
            raise LaptnetError(f"{option}: expected a whole number 0-{MAX_LEVEL}, got '{v}'") from None
        if not 0 <= k <= MAX_LEVEL:
            raise LaptnetError(f"{option}: expected a whole number 0-{MAX_LEVEL} (nuScenes' visibility levels; 0: "
                               f"no mask), got {k}")
        if k in out:
            raise LaptnetError(f"{option}: {k} given twice")
        out.append(k)
    return out


def parse_drop_cameras(values, option: str = "--drop-cameras") -> list:
    """``--drop-cameras`` values (repeatable; each comma-separated camera channels, or ``none``) -> a list of
    tuples of channels in rig order; none given -> [()] (no camera dropped)."""
    from laptnet_cli.conventions import CAMERA_CHANNELS

    if values is None or len(values) == 0:
        return [()]
    out = []
    for value in values:
        names = [n.strip() for n in str(value).split(",") if n.strip()]
        if [n.lower() for n in names] == [NONE_WORD]:
            names = []
        elif not names:
            raise LaptnetError(f"{option}: empty value; give cameras such as CAM_FRONT,CAM_BACK or '{NONE_WORD}'")
        unknown = [n for n in names if n not in CAMERA_CHANNELS]
        if unknown:
            raise LaptnetError(f"{option}: unknown camera '{unknown[0]}' (the six: {', '.join(CAMERA_CHANNELS)})")
        if len(set(names)) != len(names):
            raise LaptnetError(f"{option}: a camera appears twice in '{value}'")
        cams = tuple(c for c in CAMERA_CHANNELS if c in names)
        if cams in out:
            raise LaptnetError(f"{option}: the set {','.join(cams) or NONE_WORD} is given twice")
        out.append(cams)
    return out


def box_flags(classes, gt):
    """bool (C,): which classes the mask touches: those whose visibility levels the GT holds (gen-gt writes
    them for every box class, and eval checks that it did before any K > 0 is counted)."""
    import numpy as np

    return np.array([c in gt.visibility_classes for c in classes], bool)


def ignore_mask(true, visibility, boxes, k: int):
    """bool (B, C, H, W) of the cells left out at ``--min-visibility k``: label set, a box class, highest
    visibility level below k. ``true`` bool and ``visibility`` uint8 (B, C, H, W) (0 for map classes), torch or
    numpy alike; ``boxes`` bool (C,) (:func:`box_flags`). None for k = 0 (nothing masked)."""
    if k == 0:
        return None
    if type(true).__module__.startswith("torch"):
        import torch

        boxes = torch.as_tensor(boxes, device=true.device)
    return true & (visibility < k) & boxes[None, :, None, None]
