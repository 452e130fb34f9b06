"""``laptnet viz``: PNG pictures of samples (cameras, depth, GT, prediction) and of training curves.

Drawn with cv2 alone. BEV panels are turned so that forward is up and left is on the left: the
array ``grid[i, j]`` (i forward, j left, spec §2) is shown as ``grid[::-1, ::-1]``; the ego is
the white triangle at the grid origin, pointing forward.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from laptnet_cli.errors import LaptnetError
from laptnet_cli.eval.predict import Predictor

#: BGR colours per class (map layers under boxes); other layers get a grey.
COLOURS = {
    "drivable_area": (110, 110, 110),
    "walkway": (120, 170, 220),
    "ped_crossing": (200, 200, 255),
    "carpark_area": (90, 140, 90),
    "vehicle": (230, 120, 30),
    "human": (40, 40, 230),
    "movable_object": (0, 200, 230),
}
DRAW_ORDER = ("drivable_area", "carpark_area", "walkway", "ped_crossing", "movable_object", "human", "vehicle")
TP, FP, FN = (60, 200, 60), (40, 40, 230), (0, 165, 255)  # BGR: green, red, orange
CAMERA_LAYOUT = (("CAM_FRONT_LEFT", "CAM_FRONT", "CAM_FRONT_RIGHT"), ("CAM_BACK_LEFT", "CAM_BACK", "CAM_BACK_RIGHT"))
BG = (30, 30, 30)


def forward_up(grid: np.ndarray) -> np.ndarray:
    """(H, W, ...) array in grid order -> picture order: forward up, left on the left."""
    return grid[::-1, ::-1]


def _label(img, text, org, scale=0.5, colour=(255, 255, 255)):
    """``text`` at ``org`` (its baseline's left end) in ``colour`` with a black outline.

    The outline is the thin text's own glyphs grown by one pixel, not a second, thicker putText:
    OpenCV 5 advances thick text further per character than thin text, so a thick outline drawn
    under thin text drifted away from it along the line (every label of every picture garbled)."""
    import cv2

    font = cv2.FONT_HERSHEY_SIMPLEX
    (w, h), baseline = cv2.getTextSize(text, font, scale, 1)
    x0, y0 = max(org[0] - 2, 0), max(org[1] - h - 2, 0)
    x1, y1 = min(org[0] + w + 3, img.shape[1]), min(org[1] + baseline + 3, img.shape[0])
    if x1 <= x0 or y1 <= y0:
        return
    glyphs = np.zeros((y1 - y0, x1 - x0), np.uint8)  # (h', w') coverage of the thin text, 0..255
    cv2.putText(glyphs, text, (org[0] - x0, org[1] - y0), font, scale, 255, 1, cv2.LINE_AA)
    outline = cv2.dilate(glyphs, np.ones((3, 3), np.uint8))
    roi = img[y0:y1, x0:x1].astype(np.float32)
    for alpha, value in ((outline, (0, 0, 0)), (glyphs, colour)):
        a = (alpha.astype(np.float32) / 255.0)[..., None]  # (h', w', 1)
        roi = roi * (1 - a) + np.asarray(value, np.float32) * a
    img[y0:y1, x0:x1] = np.round(roi).astype(img.dtype)


def bev_picture(grids: dict, grid, size: int) -> np.ndarray:
    """Classes coloured over a dark background, forward up, ego marked. ``grids``: {class: bool (H, W)}."""
    import cv2

    h, w = grid.H, grid.W
    img = np.full((h, w, 3), 40, np.uint8)
    names = [c for c in DRAW_ORDER if c in grids] + [c for c in grids if c not in DRAW_ORDER]
    for name in names:
        img[grids[name]] = COLOURS.get(name, (150, 150, 150))
    img = cv2.resize(forward_up(img), (size * w // max(h, w), size * h // max(h, w)), interpolation=cv2.INTER_NEAREST)
    _draw_ego(img, grid)
    return img


def error_picture(pred: np.ndarray, true: np.ndarray, grid, size: int) -> np.ndarray:
    """True positives green, false positives red, false negatives orange."""
    import cv2

    img = np.full(pred.shape + (3,), 40, np.uint8)
    img[pred & true] = TP
    img[pred & ~true] = FP
    img[~pred & true] = FN
    img = cv2.resize(
        forward_up(img),
        (size * grid.W // max(grid.H, grid.W), size * grid.H // max(grid.H, grid.W)),
        interpolation=cv2.INTER_NEAREST,
    )
    _draw_ego(img, grid)
    return img


def _draw_ego(img, grid) -> None:
    """A triangle at the ego (x = y = 0) pointing forward (up), 4 m long."""
    import cv2

    (xmin, xmax, _), (ymin, ymax, _) = grid.xbound, grid.ybound
    ph, pw = img.shape[:2]
    row = (xmax - 0.0) / (xmax - xmin) * ph  # forward up: x = xmax at the top
    col = (ymax - 0.0) / (ymax - ymin) * pw  # left on the left: y = ymax at the left edge
    scale = ph / (xmax - xmin)
    pts = np.array(
        [[col, row - 2.5 * scale], [col - 1.0 * scale, row + 1.5 * scale], [col + 1.0 * scale, row + 1.5 * scale]]
    )
    cv2.fillPoly(img, [np.round(pts).astype(np.int32)], (255, 255, 255))


def camera_panel(dataset, token: str, depth_sample=None, preprocessing=None, width: int = 400) -> np.ndarray:
    """The six images in two rows (front row, then back row), with pooled depth cells overlaid when given."""
    import cv2

    from laptnet_cli.nuscenes.images import read_image

    rows = []
    for names in CAMERA_LAYOUT:
        tiles = []
        for name in names:
            sd = dataset.channel_data(token, name)
            image = read_image(dataset.dataroot / sd.filename)
            scale = width / image.shape[1]
            tile = cv2.resize(image, (width, int(round(image.shape[0] * scale))), interpolation=cv2.INTER_AREA)
            if depth_sample is not None:
                _overlay_depth(tile, depth_sample, name, preprocessing, scale)
            _label(tile, name, (6, 18))
            tiles.append(tile)
        rows.append(np.hstack(tiles))
    return np.vstack(rows)


def _overlay_depth(tile, depth_sample, camera, preprocessing, scale) -> None:
    """A dot at the centre of every feature cell (finest factor) with a depth, coloured by that
    depth (near red, 50 m and beyond blue): what the lift places in 3D."""
    import cv2

    from laptnet_cli.conventions import CAMERA_CHANNELS

    k = CAMERA_CHANNELS.index(camera)  # depth rows follow the spec §4 camera order
    d = min(depth_sample.maps)
    depth = depth_sample.maps[d][k]
    rows, cols = np.nonzero(depth > 0)
    r, (x0, y0) = preprocessing.resize, preprocessing.crop[:2]
    hue = np.clip(depth[rows, cols] / 50.0, 0, 1)
    colours = cv2.applyColorMap(np.uint8(255 * (1 - hue)).reshape(-1, 1), cv2.COLORMAP_JET).reshape(-1, 3)
    radius = max(1, int(round(d / r * scale / 4)))
    for rr, cc, colour in zip(rows, cols, colours, strict=True):
        u, v = ((cc + 0.5) * d + x0) / r * scale, ((rr + 0.5) * d + y0) / r * scale
        cv2.circle(tile, (int(u), int(v)), radius, tuple(int(c) for c in colour), -1, cv2.LINE_AA)


def _legend(width: int, classes) -> np.ndarray:
    img = np.full((26, width, 3), BG, np.uint8)
    x = 8
    import cv2

    for name in classes:
        cv2.rectangle(img, (x, 7), (x + 14, 21), COLOURS.get(name, (150, 150, 150)), -1)
        _label(img, name, (x + 18, 19), 0.45)
        x += 24 + 9 * len(name)
    return img


def _pad_to(img, width):
    if img.shape[1] >= width:
        return img
    pad = np.full((img.shape[0], width - img.shape[1], 3), BG, np.uint8)
    return np.hstack([img, pad])


def sample_picture(
    dataset, token, gt, depth_sample=None, preprocessing=None, prediction=None, bev_size=400
) -> np.ndarray:
    """One PNG-ready BGR image of a sample: cameras, GT BEV, and with ``prediction`` ({class: bool})
    the predicted BEV beside it and a TP/FP/FN panel per class."""
    grids = gt.grids(token)
    cams = camera_panel(dataset, token, depth_sample, preprocessing)
    gt_img = bev_picture(grids, gt.grid, bev_size)
    _label(gt_img, "ground truth (forward up)", (6, 18))
    panels = [gt_img]
    if prediction is not None:
        pred_img = bev_picture(prediction, gt.grid, bev_size)
        _label(pred_img, "prediction", (6, 18))
        panels.append(pred_img)
    bev_row = np.hstack(
        [p if i == 0 else np.hstack([np.full((p.shape[0], 8, 3), BG, np.uint8), p]) for i, p in enumerate(panels)]
    )
    parts = [cams, _legend(cams.shape[1], list(grids)), bev_row]
    if prediction is not None:
        size = max(120, min(bev_size // 2, cams.shape[1] // max(1, len(prediction)) - 8))
        tiles = []
        for name, pred in prediction.items():
            tile = error_picture(pred, grids[name], gt.grid, size)
            _label(tile, name, (4, 14), 0.4)
            tiles += [tile, np.full((tile.shape[0], 8, 3), BG, np.uint8)]
        strip = np.hstack(tiles)
        parts.append(np.full((6, strip.shape[1], 3), BG, np.uint8))
        parts.append(strip)
        key = np.full((22, cams.shape[1], 3), BG, np.uint8)
        for i, (text, colour) in enumerate((("true positive", TP), ("false positive", FP), ("false negative", FN))):
            import cv2

            cv2.rectangle(key, (8 + 160 * i, 5), (22 + 160 * i, 19), colour, -1)
            _label(key, text, (26 + 160 * i, 17), 0.45)
        parts.append(key)
    width = max(p.shape[1] for p in parts)
    return np.vstack([_pad_to(p, width) for p in parts])


def write_png(path: Path, image: np.ndarray) -> None:
    import cv2

    from laptnet_cli.shards import atomic_write_bytes

    ok, data = cv2.imencode(".png", image)
    if not ok:
        raise LaptnetError(f"{path}: PNG encoding failed")
    atomic_write_bytes(Path(path), data.tobytes())


#: The kind of a folder of viz pictures (spec §8), recorded in OUT/.laptnet/kind.json.
VIZ_KIND = "laptnet-viz"


def draw_samples(
    dataroot, version, gt_dir, out, depth_dir=None, checkpoint=None, samples=None, scene=None, device="auto",
    prefix: str = "",
) -> list:
    """Write one PNG per sample (``samples`` tokens, or every sample of ``scene``; file names start with
    ``prefix``); returns the paths."""
    from laptnet_cli.depth.format import DepthMaps
    from laptnet_cli.gt.format import GroundTruth
    from laptnet_cli.nuscenes import NuScenesDataset

    if not samples and not scene:
        raise LaptnetError("--sample or --scene: say which sample(s) to draw")
    from laptnet_cli.outputs import check_output_folder

    inputs = (("--dataroot", dataroot), ("--gt", gt_dir), ("--depth", depth_dir),
              ("the run folder of --checkpoint", Path(checkpoint).absolute().parent if checkpoint else None))
    check_output_folder(out, VIZ_KIND, "--out", inputs, command="viz")
    dataset = NuScenesDataset(dataroot, version)
    gt = GroundTruth.open(gt_dir)
    depth = DepthMaps.open(depth_dir) if depth_dir else None
    ckpt = None
    if checkpoint:
        from laptnet_cli.checkpoint import check_inputs_match, load_checkpoint

        if depth is None:
            raise LaptnetError("--checkpoint: a prediction needs --depth too")
        ckpt = load_checkpoint(checkpoint)
        check_inputs_match(ckpt, str(checkpoint), gt, depth)
    tokens = list(samples or [])
    if scene:
        names = {s.name for s in dataset.scenes}
        if scene not in names:
            raise LaptnetError(
                f"--scene: no scene '{scene}' in {version} (scenes: {', '.join(sorted(names)[:10])} ...)"
            )
        tokens += [s.token for s in dataset.samples() if s.scene_name == scene]
    for token in tokens:
        dataset.sample(token)  # LaptnetError for an unknown token
        if token not in gt:
            raise LaptnetError(f"{Path(gt_dir) / 'manifest.json'}: no ground truth for sample {token}")
    predict = None
    if ckpt is not None:
        from laptnet_cli.device import Dist, resolve_device

        predict = Predictor(ckpt, dataset, gt, depth, resolve_device(device, Dist()))
    out = Path(out)
    pictures = []  # every picture is drawn before any is written: a bad image leaves no partial set
    for token in tokens:
        prediction = predict(token) if predict is not None else None
        image = sample_picture(
            dataset, token, gt, depth.get(token) if depth else None, depth.preprocessing if depth else None, prediction
        )
        sample = dataset.sample(token)
        pictures.append((out / f"{prefix}{sample.scene_name}_{sample.timestamp}_{token[:8]}.png", image))
    from laptnet_cli.outputs import mark_folder

    mark_folder(out, VIZ_KIND)
    for path, image in pictures:
        write_png(path, image)
    return [path for path, _ in pictures]


# --- training curves ------------------------------------------------------------------------------
def step_ticks(lo: float, hi: float, most: int = 6) -> list:
    """Whole steps in [lo, hi] at a round spacing (1, 2 or 5 x 10^k), at most ``most`` of them: the
    step axis once read "3 4 4" (a 3-step run) and "125 312 500" (fractions of the range, rounded)."""
    first, last = int(np.ceil(lo)), int(np.floor(hi))
    span = max(last - first, 1)
    spacing = next(m * 10**k for k in range(20) for m in (1, 2, 5) if span / (m * 10**k) < most)
    start = -(-first // spacing) * spacing
    return list(range(start, last + 1, spacing))


def metrics_picture(lines: list, width: int = 900, height: int = 360) -> np.ndarray:
    """Loss (left panel) and validation IoU per class (right panel) against step, drawn with cv2."""
    import cv2

    img = np.full((height, width, 3), 255, np.uint8)
    steps = np.array([m["step"] for m in lines], float)
    panels = [("training loss", {"loss": np.array([m["loss"] for m in lines], float)})]
    classes = list(lines[-1].get("iou", {}))
    if classes:
        panels.append(
            (
                "validation IoU %",
                {c: np.array([100 * (m.get("iou", {}).get(c) or 0.0) for m in lines], float) for c in classes},
            )
        )
    pw = width // len(panels)
    for p, (title, series) in enumerate(panels):
        x0, x1, y0, y1 = p * pw + 60, (p + 1) * pw - 20, 30, height - 40
        cv2.rectangle(img, (x0, y0), (x1, y1), (0, 0, 0), 1)
        cv2.putText(img, title, (x0, y0 - 10), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
        values = np.concatenate(list(series.values()))
        lo, hi = (0.0, max(100.0, values.max())) if p == 1 else (min(0.0, values.min()), max(values.max(), 1e-6))
        s_lo, s_hi = steps.min(), max(steps.max(), steps.min() + 1)
        for frac in (0.0, 0.5, 1.0):
            y = int(y1 - frac * (y1 - y0))
            cv2.putText(
                img, f"{lo + frac * (hi - lo):.3g}", (x0 - 55, y + 4), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1
            )
        for tick in step_ticks(s_lo, s_hi):
            x = int(round(x0 + (tick - s_lo) / (s_hi - s_lo) * (x1 - x0)))
            cv2.line(img, (x, y1), (x, y1 + 4), (0, 0, 0), 1)
            cv2.putText(img, str(tick), (x - 4 * len(str(tick)), y1 + 16), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1)
        cv2.putText(img, "step", ((x0 + x1) // 2 - 15, y1 + 32), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1)
        for k, (name, ys) in enumerate(series.items()):
            colour = COLOURS.get(name, (0, 0, 0))
            xs = x0 + (steps - s_lo) / (s_hi - s_lo) * (x1 - x0)
            yy = y1 - (ys - lo) / (hi - lo) * (y1 - y0)
            pts = np.stack([xs, yy], 1).round().astype(np.int32)
            cv2.polylines(img, [pts], False, colour, 2, cv2.LINE_AA)
            for pt in pts:
                cv2.circle(img, tuple(int(v) for v in pt), 3, colour, -1)
            if len(series) > 1:
                cv2.putText(
                    img, name, (x0 + 6, y0 + 16 + 15 * k), cv2.FONT_HERSHEY_SIMPLEX, 0.4, colour, 1, cv2.LINE_AA
                )
    return img


def draw_metrics(run, out=None) -> Path:
    """RUN/metrics.jsonl -> a PNG (default RUN/metrics.png)."""
    import sys

    from laptnet_cli.train.run_folder import RunFolder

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
