"""Pictures of samples and of training curves, drawn with cv2 alone (numpy BGR images, no file
written): what ``laptnet viz`` writes as PNGs and ``laptnet train --tensorboard`` logs at each checkpoint.

BEV panels are turned so that forward is up and left is on the left: the array ``grid[i, j]``
(i forward, j left, spec §2) is shown as ``grid[::-1, ::-1]``; the ego is the white triangle at
the grid origin, pointing forward.
"""

from __future__ import annotations

import numpy as np

#: A qualitative palette (Tableau 10, plus navy and magenta), RGB: twelve colours that stay apart from each other
#: (CIE76 Delta E >= 25) and from both backgrounds they are drawn on, the white of metrics.png and the dark grey
#: of the BEV panels (>= 35): tests/test_viz_palette.py measures it.
PALETTE = ((31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189), (140, 86, 75),
           (227, 119, 194), (127, 127, 127), (188, 189, 34), (23, 190, 207), (0, 0, 128), (200, 0, 140))
#: The palette entry each known class prefers, so that a class keeps its colour from picture to picture.
PREFERRED = {
    "vehicle": 0, "movable_object": 1, "carpark_area": 2, "human": 3, "stop_line": 4, "walkway": 5,
    "ped_crossing": 6, "drivable_area": 7, "road_segment": 8, "lane": 9, "road_block": 10, "divider": 11,
    "lane_divider": 11, "road_divider": 10,
    "car": 0, "truck": 9, "bus": 4, "trailer": 5, "construction_vehicle": 8, "pedestrian": 3, "motorcycle": 6,
    "bicycle": 11, "traffic_cone": 1, "barrier": 10,
}
#: Drawing order of the BEV panels, later over earlier: the map's regions (largest first), then the boxes
#: (largest first); classes not named here go after the regions (map layers) or after the boxes.
DRAW_ORDER = ("drivable_area", "road_segment", "lane", "carpark_area", "walkway", "ped_crossing", "road_block",
              "stop_line", "divider", "road_divider", "lane_divider",
              "vehicle", "car", "bus", "truck", "trailer", "construction_vehicle", "movable_object", "barrier",
              "traffic_cone", "bicycle", "motorcycle", "human", "pedestrian")
FIRST_BOX = DRAW_ORDER.index("vehicle")


def draw_order(classes) -> list:
    """``classes`` in the order they are drawn (later over earlier): :data:`DRAW_ORDER`'s regions, other map
    layers, its boxes, other classes."""
    from laptnet_cli.conventions import MAP_LINE_LAYERS, MAP_POLYGON_LAYERS

    maps = set(MAP_POLYGON_LAYERS) | set(MAP_LINE_LAYERS)
    classes = list(dict.fromkeys(classes))
    known = sorted((c for c in classes if c in DRAW_ORDER), key=DRAW_ORDER.index)
    regions = [c for c in known if DRAW_ORDER.index(c) < FIRST_BOX]
    boxes = [c for c in known if DRAW_ORDER.index(c) >= FIRST_BOX]
    layers = [c for c in classes if c not in DRAW_ORDER and c in maps]
    others = [c for c in classes if c not in DRAW_ORDER and c not in maps]
    return regions + layers + boxes + others


def class_colours(classes) -> dict:
    """``{class: BGR}`` for the classes of one picture, each a different colour (up to the palette's twelve;
    past them, golden-angle hues): a known class its :data:`PREFERRED` colour unless another class of the
    picture drawn before it took it, any other class the first colour none of them uses. The same classes
    get the same colours in every picture (the key, the BEV panels and metrics.png)."""
    import colorsys

    names = draw_order(classes)
    chosen = {}
    for name in names:  # known classes first, in drawing order, then the others
        want = PREFERRED.get(name)
        if want is not None and want not in chosen.values():
            chosen[name] = want
    free = (k for k in range(len(PALETTE)) if k not in chosen.values())
    out, extra = {}, 0
    for name in names:
        k = chosen[name] if name in chosen else next(free, None)
        if k is None:  # more classes than the palette holds
            rgb = colorsys.hsv_to_rgb((extra * 0.618034) % 1.0, 0.9, 0.85)
            r, g, b = (int(round(255 * v)) for v in rgb)
            extra += 1
        else:
            r, g, b = PALETTE[k]
        out[name] = (b, g, r)
    return out


#: The colours of the default classes (BGR), as one picture of them has them.
COLOURS = class_colours(("vehicle", "human", "movable_object", "drivable_area", "walkway", "ped_crossing",
                         "carpark_area"))
TP, FP, FN = (60, 200, 60), (40, 40, 230), (0, 165, 255)  # BGR: green, red, orange
CAMERA_LAYOUT = (("CAM_FRONT_LEFT", "CAM_FRONT", "CAM_FRONT_RIGHT"), ("CAM_BACK_LEFT", "CAM_BACK", "CAM_BACK_RIGHT"))
BG = (30, 30, 30)
GAP = 4  # px between panels
DEPTH_FAR = 50.0  # m: depth dots at and beyond this are blue
DOT_RADIUS = 2  # px: the depth dots on the camera images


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
    colours = class_colours(grids)
    for name in draw_order(grids):  # later over earlier: the map's regions, then the boxes
        img[grids[name]] = colours[name]
    img = cv2.resize(forward_up(img), (size * w // max(h, w), size * h // max(h, w)), interpolation=cv2.INTER_NEAREST)
    _draw_ego(img, grid)
    return img


def pillar_picture(points: np.ndarray, grid, size: int) -> np.ndarray:
    """The pillar occupancy the LiDAR models see: the points (P, >=2, grid frame) per grid cell, brighter
    for more (log scale), forward up, ego marked."""
    import cv2

    h, w = grid.H, grid.W
    (xmin, _, dx), (ymin, _, dy) = grid.xbound, grid.ybound
    i = np.floor((points[:, 0].astype(np.float64) - xmin) / dx).astype(np.int64)
    j = np.floor((points[:, 1].astype(np.float64) - ymin) / dy).astype(np.int64)
    inside = (i >= 0) & (i < h) & (j >= 0) & (j < w)
    counts = np.bincount(i[inside] * w + j[inside], minlength=h * w).reshape(h, w)
    level = np.log1p(counts) / max(np.log1p(counts.max()), 1e-9)  # (H, W) in [0, 1]
    img = np.full((h, w, 3), 40, np.uint8)
    occupied = counts > 0
    img[occupied] = (90 + 165 * level[occupied])[:, None].astype(np.uint8)  # grey to white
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


def _depth_colours(metres: np.ndarray) -> np.ndarray:
    """(n,) depths in metres -> (n, 3) BGR: red near, blue at ``DEPTH_FAR`` m and beyond (JET)."""
    import cv2

    hue = np.clip(np.asarray(metres, np.float32) / DEPTH_FAR, 0, 1)
    return cv2.applyColorMap(np.uint8(np.round(255 * (1 - hue))).reshape(-1, 1), cv2.COLORMAP_JET).reshape(-1, 3)


def _overlay_depth(tile, depth_sample, camera, preprocessing, scale) -> None:
    """A small dot (radius ``DOT_RADIUS`` px, with a dark rim) at the centre of every feature cell (finest
    factor) with a depth, coloured by that depth (near red, 50 m and beyond blue): what the lift places in
    3D. The dots are small so that the image stays readable under them (once 12-14 px discs on every
    cell hid it)."""
    import cv2

    from laptnet_cli.conventions import CAMERA_CHANNELS

    k = CAMERA_CHANNELS.index(camera)  # depth rows follow the spec §4 camera order
    d = min(depth_sample.maps)
    depth = depth_sample.maps[d][k]
    rows, cols = np.nonzero(depth > 0)
    r, (x0, y0) = preprocessing.resize, preprocessing.crop[:2]
    colours = _depth_colours(depth[rows, cols])
    for rr, cc, colour in zip(rows, cols, colours, strict=True):
        u, v = ((cc + 0.5) * d + x0) / r * scale, ((rr + 0.5) * d + y0) / r * scale
        cv2.circle(tile, (int(u), int(v)), DOT_RADIUS + 1, (0, 0, 0), -1, cv2.LINE_AA)
        cv2.circle(tile, (int(u), int(v)), DOT_RADIUS, tuple(int(c) for c in colour), -1, cv2.LINE_AA)


def _scale_bar(img, grid) -> None:
    """A metre scale bar at the bottom left of a BEV panel: a round length (1, 2, 5 x 10^k m) near a
    fifth of the panel's forward extent."""
    import cv2

    extent = grid.xbound[1] - grid.xbound[0]
    px_per_m = img.shape[0] / extent
    metres = min((m * 10**k for k in range(-1, 4) for m in (1, 2, 5)), key=lambda v: abs(v - extent / 5))
    length = int(round(metres * px_per_m))
    x0, y = 10, img.shape[0] - 10
    for colour, thick in (((0, 0, 0), 4), ((255, 255, 255), 2)):
        cv2.line(img, (x0, y), (x0 + length, y), colour, thick)
        for x in (x0, x0 + length):
            cv2.line(img, (x, y - 5), (x, y + 3), colour, thick)
    _label(img, f"{metres:g} m", (x0 + 2, y - 8), 0.45)


def _legend(width: int, classes, depth: bool = False, errors: bool = False) -> np.ndarray:
    """One strip: the class colours; with ``depth`` the depth colour bar (metres); with ``errors`` the
    TP/FP/FN key."""
    import cv2

    img = np.full((30, width, 3), BG, np.uint8)
    x = 8
    colours = class_colours(classes)
    if len(classes) > 1:
        _label(img, "drawn in this order (later on top):", (x, 20), 0.4)
        x += 8 + cv2.getTextSize("drawn in this order (later on top):", cv2.FONT_HERSHEY_SIMPLEX, 0.4, 1)[0][0]
    for name in draw_order(classes):
        cv2.rectangle(img, (x, 8), (x + 14, 22), colours[name], -1)
        _label(img, name, (x + 18, 20), 0.45)
        x += 28 + cv2.getTextSize(name, cv2.FONT_HERSHEY_SIMPLEX, 0.45, 1)[0][0]
    if errors:
        x += 12
        for text, colour in (("true positive", TP), ("false positive", FP), ("false negative", FN)):
            cv2.rectangle(img, (x, 8), (x + 14, 22), colour, -1)
            _label(img, text, (x + 18, 20), 0.45)
            x += 28 + cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, 0.45, 1)[0][0]
    if depth:
        x += 12
        _label(img, "depth:", (x, 20), 0.45)
        x += 58
        bar_w = 200
        colours = _depth_colours(np.linspace(0, DEPTH_FAR, bar_w))  # (bar_w, 3)
        img[5:15, x:x + bar_w] = colours[None]
        for metres in range(0, int(DEPTH_FAR) + 1, 10):
            tx = x + int(round(metres / DEPTH_FAR * (bar_w - 1)))
            cv2.line(img, (tx, 15), (tx, 18), (255, 255, 255), 1)
            text = f"{metres}+ m" if metres == DEPTH_FAR else str(metres)
            _label(img, text, (max(tx - 6, 0), 28), 0.33)
    return img


def _pad_to(img, width):
    if img.shape[1] >= width:
        return img
    pad = np.full((img.shape[0], width - img.shape[1], 3), BG, np.uint8)
    return np.hstack([img, pad])


def _gap(height: int, width: int = GAP) -> np.ndarray:
    return np.full((height, width, 3), BG, np.uint8)


def _fit_label(img, text, org, scale, colour=(255, 255, 255)) -> None:
    """``_label`` with the scale shrunk (down to 0.3) until the text fits the image's width."""
    import cv2

    while scale > 0.3 and org[0] + cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, scale, 1)[0][0] > img.shape[1] - 4:
        scale -= 0.05
    _label(img, text, org, scale, colour)


def _iou_text(pred: np.ndarray, true: np.ndarray) -> str:
    union = int((pred | true).sum())
    return f"IoU {100 * int((pred & true).sum()) / union:.1f} %" if union else "IoU - (empty)"


def sample_title(sample) -> str:
    """A picture's title line for a dataset sample: ``scene-0003 (Night, rain) | sample 1a2b3c4d``."""
    return f"{sample.scene_name} ({sample.scene_description}) | sample {sample.token[:8]}"


def sample_picture(
    dataset, token, gt, depth_sample=None, preprocessing=None, prediction=None, bev_size=None, predictions=None,
    title=None, points=None,
) -> np.ndarray:
    """One PNG-ready BGR image of a sample.

    Laid out to fill its width: a title line (``title``); the six cameras with the BEV ground truth beside
    them (as tall as the two camera rows); one key strip (class colours, the depth colour bar with a depth
    sample, the TP/FP/FN key with predictions); then per prediction one row: its label, the predicted BEV
    and a TP/FP/FN panel per class (with the class's IoU), the tiles sized to fill the row. ``predictions``:
    [(label, {class: bool (H, W)})]; ``prediction`` is one unlabelled prediction. ``bev_size``: the GT
    panel's longer side (default: the cameras' height). BEV panels carry a metre scale bar. ``points``: the
    LiDAR points (P, 4) a point model sees, drawn as their pillar occupancy beside the ground truth."""
    preds = list(predictions or [])
    if prediction is not None:
        preds.append(("prediction", prediction))
    grids = gt.grids(token)
    grid = gt.grid
    cams = camera_panel(dataset, token, depth_sample, preprocessing)
    gt_img = bev_picture(grids, grid, bev_size or cams.shape[0] * max(grid.H, grid.W) // grid.H)
    _label(gt_img, "ground truth (forward up)", (6, 18))
    _scale_bar(gt_img, grid)
    height = max(cams.shape[0], gt_img.shape[0])
    top = np.hstack([_pad_to_height(cams, height), _gap(height), _pad_to_height(gt_img, height)])
    if points is not None:
        occupancy = pillar_picture(points, grid, gt_img.shape[0] * max(grid.H, grid.W) // grid.H)
        _label(occupancy, f"LiDAR pillars ({len(points)} points)", (6, 18))
        _scale_bar(occupancy, grid)
        top = np.hstack([top, _gap(height), _pad_to_height(occupancy, height)])
    width = top.shape[1]
    parts = []
    if title:
        bar = np.full((30, width, 3), BG, np.uint8)
        _fit_label(bar, title, (8, 21), 0.6)
        parts.append(bar)
    parts += [top, _legend(width, list(grids), depth=depth_sample is not None, errors=bool(preds))]
    for label, pred_grids in preds:
        n = 1 + len(pred_grids)
        tile_w = (width - GAP * (n - 1)) // n  # the row fills the picture's width: no empty part beside it
        size = tile_w * max(grid.H, grid.W) // grid.W  # bev_picture's ``size`` is the longer side
        pred_img = bev_picture(pred_grids, grid, size)
        _label(pred_img, "prediction", (6, 18))
        _scale_bar(pred_img, grid)
        tiles = [pred_img]
        for name, pred in pred_grids.items():
            tile = error_picture(pred, grids[name], grid, size)
            _fit_label(tile, f"{name}  {_iou_text(pred, grids[name])}", (6, 18), 0.5)
            tiles.append(tile)
        head = np.full((26, width, 3), BG, np.uint8)
        _fit_label(head, label, (8, 19), 0.55, (140, 230, 255))
        row = np.hstack([t if i == 0 else np.hstack([_gap(t.shape[0]), t]) for i, t in enumerate(tiles)])
        parts += [head, row]
    width = max(p.shape[1] for p in parts)
    return np.vstack([_pad_to(p, width) for p in parts])


def _pad_to_height(img, height):
    if img.shape[0] >= height:
        return img
    return np.vstack([img, np.full((height - img.shape[0], img.shape[1], 3), BG, np.uint8)])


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
    """Loss (left panel: every line, the --log-every ones too) and validation IoU per class (right
    panel: the lines with "iou") against step, drawn with cv2."""
    import cv2

    img = np.full((height, width, 3), 255, np.uint8)
    panels = [("training loss", np.array([m["step"] for m in lines], float),
               {"loss": np.array([m["loss"] for m in lines], float)})]
    validated = [m for m in lines if m.get("iou")]
    classes = list(validated[-1]["iou"]) if validated else []
    if classes:
        panels.append(
            (
                "validation IoU %",
                np.array([m["step"] for m in validated], float),
                {c: np.array([100 * (m["iou"].get(c) or 0.0) for m in validated], float) for c in classes},
            )
        )
    pw = width // len(panels)
    for p, (title, steps, series) in enumerate(panels):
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
        colours = class_colours(series) if len(series) > 1 else {name: (0, 0, 0) for name in series}
        for k, (name, ys) in enumerate(series.items()):
            colour = colours[name]
            xs = x0 + (steps - s_lo) / (s_hi - s_lo) * (x1 - x0)
            yy = y1 - (ys - lo) / (hi - lo) * (y1 - y0)
            pts = np.stack([xs, yy], 1).round().astype(np.int32)
            cv2.polylines(img, [pts], False, colour, 2, cv2.LINE_AA)
            for pt in pts if len(pts) <= 50 else ():  # a dot per point while they stay apart
                cv2.circle(img, tuple(int(v) for v in pt), 3, colour, -1)
            if len(series) > 1:
                cv2.putText(
                    img, name, (x0 + 6, y0 + 16 + 15 * k), cv2.FONT_HERSHEY_SIMPLEX, 0.4, colour, 1, cv2.LINE_AA
                )
    return img
