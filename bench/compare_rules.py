"""The two raster rules of gen-gt side by side: IoU between them per class, and a picture of one sample.

Runs ``gen-gt`` under ``--raster-rule exact`` and ``--raster-rule field`` on the same dataset and
prints, per class, the IoU between the two label sets (sum of intersections over sum of unions
over all samples, spec §5) and their positive cells, as the Markdown table of docs/gen-gt.md.
With ``--picture FILE`` it also draws one sample under both rules (PNG, forward up, left to the
left): the whole grid, and a 20 m x 20 m window where the small objects are.

Usage: ``python bench/compare_rules.py [--picture docs/images/raster-rules.png]`` generates the
``laptnet synth`` default world (4 scenes x 8 samples, seed 0; 160 x 90 images, which the ground
truth does not depend on) in a temporary folder; or pass ``--dataroot D --version V``.
"""

from __future__ import annotations

import argparse
import os
import tempfile
from pathlib import Path

import cv2
import numpy as np

from laptnet_cli.conventions import DEFAULT_CLASSES, GridConfig
from laptnet_cli.gt.format import GroundTruth
from laptnet_cli.gt.stage import generate_gt

#: BGR colours of the picture, painted in this order (boxes over map layers).
COLOURS = {"drivable_area": (200, 200, 200), "walkway": (140, 190, 140), "vehicle": (200, 110, 30),
           "movable_object": (0, 140, 255), "human": (40, 40, 220)}


def compare(exact: GroundTruth, field: GroundTruth) -> dict:
    """Per class: intersection, union, IoU and the positive cells of each rule, over all samples: the
    IoUCounts of ``laptnet score`` (field scored against exact); field's cells = union + intersection - exact's."""
    from laptnet_cli.eval.score import count_pairs

    assert exact.tokens == field.tokens
    whole = np.ones((1, exact.grid.H, exact.grid.W), bool)
    counts, _ = count_pairs(exact, field, exact.classes, {t: [1] for t in exact.tokens}, whole)
    inter, union, positives = (a[0, 0] for a in (counts.inter, counts.union, counts.positives))
    return {name: np.array([inter[j], union[j], positives[j], union[j] + inter[j] - positives[j]], dtype=np.int64)
            for j, name in enumerate(exact.classes)}


def paint(grids: dict, cell_px: int, window=None) -> np.ndarray:
    """BGR image of one sample's grids, forward up and left to the left; ``window`` = (i0, j0, n) cells."""
    first = next(iter(grids.values()))
    i0, j0, n = window or (0, 0, first.shape[0])
    img = np.full((n, first.shape[1] if window is None else n, 3), 255, dtype=np.uint8)
    for name, colour in COLOURS.items():
        if name in grids:
            img[grids[name][i0 : i0 + n, j0 : j0 + img.shape[1]]] = colour
    img = np.ascontiguousarray(img[::-1, ::-1])  # row 0 = farthest forward, column 0 = farthest left
    img = cv2.resize(img, None, fx=cell_px, fy=cell_px, interpolation=cv2.INTER_NEAREST)
    if window is not None:  # cell boundaries
        img[::cell_px, :] = img[::cell_px, :] * 0.8
        img[:, ::cell_px] = img[:, ::cell_px] * 0.8
    return img


def picture(exact: GroundTruth, field: GroundTruth, path: Path, token: str | None = None) -> str:
    """Write the 2 x 2 picture (whole grid, then the window) and return the sample's token."""
    grid = exact.grid
    n = int(round(20.0 / grid.xbound[2]))  # a 20 m window
    best = None
    for tok, grids in exact:  # the sample and window with most small-object cells, unless a token is given
        if token is not None and tok != token:
            continue
        small = sum(grids[c].astype(np.int64) for c in ("human", "movable_object") if c in grids)
        csum = np.pad(np.cumsum(np.cumsum(small, 0), 1), ((1, 0), (1, 0)))
        counts = csum[n:, n:] - csum[:-n, n:] - csum[n:, :-n] + csum[:-n, :-n]
        i0, j0 = np.unravel_index(np.argmax(counts), counts.shape)
        if best is None or counts[i0, j0] > best[0]:
            best = (counts[i0, j0], tok, (int(i0), int(j0), n))
    _, token, window = best
    full_px, zoom_px = 2, max(1, (grid.H * 2) // n)
    panels = []
    for gt, label in ((exact, "exact (cell centres)"), (field, "field (LSS / devkit)")):
        grids = gt.grids(token)
        top, bottom = paint(grids, full_px), paint(grids, zoom_px, window)
        i0, j0, _ = window  # the window's outline on the whole grid (turned like the picture)
        r0, c0 = (grid.H - i0 - n) * full_px, (grid.W - j0 - n) * full_px
        cv2.rectangle(top, (c0, r0), (c0 + n * full_px - 1, r0 + n * full_px - 1), (0, 0, 0), 1)
        centre = (grid.W * full_px // 2, grid.H * full_px // 2)
        cv2.drawMarker(top, centre, (0, 0, 0), cv2.MARKER_TRIANGLE_UP, 10, 2)
        bottom = cv2.resize(bottom, (top.shape[1], top.shape[1]), interpolation=cv2.INTER_NEAREST)
        column = np.vstack([top, np.full((8, top.shape[1], 3), 255, np.uint8), bottom])
        head = np.full((28, top.shape[1], 3), 255, np.uint8)
        cv2.putText(head, label, (6, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (0, 0, 0), 1, cv2.LINE_AA)
        panels.append(np.vstack([head, column]))
    gap = np.full((panels[0].shape[0], 12, 3), 255, np.uint8)
    image = np.hstack([panels[0], gap, panels[1]])
    legend = np.full((26, image.shape[1], 3), 255, np.uint8)
    x = 6
    for name, colour in COLOURS.items():
        cv2.rectangle(legend, (x, 7), (x + 12, 19), colour, -1)
        cv2.putText(legend, name, (x + 16, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
        x += 24 + 9 * len(name)
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), np.vstack([image, legend]), [cv2.IMWRITE_PNG_COMPRESSION, 9])
    return token


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--dataroot", help="An existing dataset (default: generate the laptnet synth default world)")
    parser.add_argument("--version", default="v1.0-synth")
    parser.add_argument("--picture", type=Path, help="Write the picture of one sample under both rules here (PNG)")
    parser.add_argument("--sample", help="The sample token of the picture (default: most small-object cells)")
    args = parser.parse_args()

    tmp = tempfile.TemporaryDirectory(prefix="compare_rules_")
    os.environ.setdefault("LAPTNET_CACHE_DIR", str(Path(tmp.name) / "cache"))
    dataroot = Path(args.dataroot) if args.dataroot else Path(tmp.name) / "synth"
    if not args.dataroot:
        from laptnet_cli.synth import generate_dataset

        generate_dataset(dataroot, version=args.version, image_size=(160, 90), progress=False)
    outs = {}
    for rule in ("exact", "field"):
        outs[rule] = Path(tmp.name) / rule
        generate_gt(dataroot, args.version, outs[rule], classes=DEFAULT_CLASSES, grid=GridConfig(), progress=False,
                    raster_rule=rule)
    exact, field = GroundTruth.open(outs["exact"]), GroundTruth.open(outs["field"])
    stats = compare(exact, field)
    print(f"{len(exact)} samples, grid {exact.grid.H} x {exact.grid.W}\n")
    print("| class | IoU exact vs field | cells, exact | cells, field | field / exact |")
    print("|---|---|---|---|---|")
    for name, (inter, union, n_exact, n_field) in stats.items():
        print(f"| {name} | {inter / union:.3f} | {n_exact} | {n_field} | {n_field / n_exact:.2f} |")
    if args.picture:
        token = picture(exact, field, args.picture, args.sample)
        print(f"\npicture of sample {token} ({exact.meta(token)['scene_name']}): {args.picture} "
              f"({args.picture.stat().st_size / 1e3:.0f} kB)")
    tmp.cleanup()


if __name__ == "__main__":
    main()
