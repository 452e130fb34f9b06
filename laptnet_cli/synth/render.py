"""Camera images of the synthetic world (ground by map layer, boxes with depth order and shading).

The ground is intersected analytically for every full-resolution pixel and coloured from the
town's label raster (asphalt, walkway, zebra stripes, lane markings, grass) with world-space
texture, so the map is crisp at full resolution. Boxes (buildings, poles, actor parts) are
ray-cast at an internal resolution (``SynthConfig.internal_scale``) with the shared slab-test
caster, shaded by face normal against a sun direction, and composited over the ground with an
antialiased coverage mask. Night images are dark with headlight fall-off, lit windows and
sensor noise; rain images are dimmer, blurred and streaked.

Everything is vectorised over pixels; randomness comes from the generator passed in, so a frame
is reproducible on its own.
"""

from __future__ import annotations

from collections import OrderedDict
from functools import lru_cache

import cv2
import numpy as np

from laptnet_cli.geometry import invert_transform
from laptnet_cli.synth.layout import CARPARK, CROSSING, DRIVABLE, MARKING, PLAZA, TERRAIN, WALKWAY
from laptnet_cli.synth.raycast import ACTOR, BUILDING, cast, ground_hit, pinhole_windows, world_normals

#: Ground colours (RGB, 0..1) by raster label; tests compare pixels against these.
PALETTE = {
    TERRAIN: (0.30, 0.40, 0.20),
    DRIVABLE: (0.27, 0.27, 0.29),
    WALKWAY: (0.68, 0.63, 0.55),
    CROSSING: (0.90, 0.90, 0.88),
    CARPARK: (0.38, 0.36, 0.33),
    MARKING: (0.92, 0.90, 0.80),
    PLAZA: (0.56, 0.54, 0.50),
}
_PAL = np.array([PALETTE[k] for k in range(len(PALETTE))], dtype=np.float32)
SKY_HORIZON = np.array([0.78, 0.84, 0.90], dtype=np.float32)
SKY_ZENITH = np.array([0.40, 0.56, 0.82], dtype=np.float32)
NIGHT_SKY = np.array([0.015, 0.02, 0.045], dtype=np.float32)
FAR = 600.0  # camera z-depth beyond which nothing is drawn (sky)
BOX_RANGE = 260.0  # metres: boxes further away are not cast


@lru_cache(maxsize=1)
def _noise_tiles():
    """Two tileable noise textures (fine, coarse) in [-1, 1], fixed: texture is part of the world."""
    rng = np.random.default_rng(20240611)
    tiles = []
    for blur in (1.2, 3.0):
        n = rng.normal(0, 1, (256, 256)).astype(np.float32)
        n = cv2.GaussianBlur(np.tile(n, (3, 3)), (0, 0), blur)[256:512, 256:512]
        tiles.append(n / (np.abs(n).max() + 1e-6))
    return tiles


def _texture(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    fine, coarse = _noise_tiles()
    fi = (np.floor(x / 0.035).astype(np.int64) & 255, np.floor(y / 0.035).astype(np.int64) & 255)
    ci = (np.floor(x / 0.45).astype(np.int64) & 255, np.floor(y / 0.45).astype(np.int64) & 255)
    return 0.6 * fine[fi[1], fi[0]] + 0.4 * coarse[ci[1], ci[0]]


def pixel_rays(K: np.ndarray, width: int, height: int, scale: float = 1.0) -> np.ndarray:
    """Camera-frame rays (h, w, 3) through pixel centres of a ``scale``-resized grid, with z = 1
    (so a ray parameter is the camera depth)."""
    w, h = int(round(width * scale)), int(round(height * scale))
    u = (np.arange(w, dtype=np.float64) + 0.5) / scale
    v = (np.arange(h, dtype=np.float64) + 0.5) / scale
    Kinv = np.linalg.inv(K)
    uu, vv = np.meshgrid(u, v)
    rays = np.stack([uu, vv, np.ones_like(uu)], -1) @ Kinv.T
    return rays / rays[..., 2:3]


#: Pixel-ray grids by (intrinsics, image size, scale): the six cameras of the last two scenes a
#: process rendered (~16 MB a scene at the defaults). Bounded, because a worker renders scene
#: after scene and each scene has its own jittered intrinsics.
_RAYS: OrderedDict = OrderedDict()
_RAYS_MAX = 12


def _camera_rays(world, channel: str, scale: float) -> np.ndarray:
    """Pixel rays of a camera at the internal resolution (float32), from the bounded cache."""
    K = world.rig[channel].intrinsic
    W, H = world.config.image_size
    key = (K.tobytes(), W, H, float(scale))
    rays = _RAYS.get(key)
    if rays is None:
        rays = pixel_rays(K, W, H, scale).astype(np.float32)
        _RAYS[key] = rays
        while len(_RAYS) > _RAYS_MAX:
            _RAYS.popitem(last=False)
    else:
        _RAYS.move_to_end(key)
    return rays


def clear_ray_cache() -> None:
    _RAYS.clear()


@lru_cache(maxsize=2)
def _grain(width: int, height: int) -> np.ndarray:
    """Fixed sensor-grain pattern (a little larger than the image; frames take random offsets)."""
    rng = np.random.default_rng(99)
    return rng.normal(0, 1, (height + 32, width + 32, 3)).astype(np.float32)


def render_camera(world, channel: str, sample: int, prims, rng: np.random.Generator):
    """Render one key-frame image. Returns (BGR uint8 image (H, W, 3), actor id buffer (h, w)
    int32 at the internal resolution: actor index, -2 static structure, -1 ground / sky,
    internal scale). Geometry, shading and lighting are computed at the internal resolution
    and upscaled; rain blur, streaks and sensor grain are applied at full resolution."""
    cfg = world.config
    W, H = cfg.image_size
    scale = cfg.internal_scale
    us = int(world.camera_us[channel][sample])
    K = world.rig[channel].intrinsic
    g_from_c = world.global_from_sensor(channel, us)
    c_from_g = invert_transform(g_from_c)
    origin = g_from_c[:3, 3]
    night, rain = world.night, world.rain
    f32 = np.float32

    rays_c = _camera_rays(world, channel, scale)
    d_g = rays_c @ g_from_c[:3, :3].T.astype(f32)
    ray_len = np.sqrt(np.sum(d_g * d_g, axis=-1))
    h_i, w_i = d_g.shape[:2]

    # -- ground -------------------------------------------------------------------------------------
    t_g = ground_hit(origin, d_g, FAR)
    ground = np.isfinite(t_g)
    tg = np.where(ground, t_g, f32(0))
    town = world.town
    gx = tg * d_g[..., 0] + f32(origin[0] - town.raster_origin[0])  # raster-relative metres
    gy = tg * d_g[..., 1] + f32(origin[1] - town.raster_origin[1])
    labels = town.label_at_offset(gx, gy)
    labels[~ground] = TERRAIN
    dist = tg * ray_len
    amp = np.clip(f32(1) - dist / f32(90), f32(0.15), f32(1))
    tex = f32(1) + f32(0.16) * amp * _texture(gx, gy)
    img = _PAL[labels] * tex[..., None]
    if rain:  # wet asphalt is darker
        img *= np.where((labels == DRIVABLE) | (labels == CARPARK), f32(0.75), f32(0.9))[..., None]

    # -- boxes --------------------------------------------------------------------------------------
    depth = np.where(ground, t_g, f32(FAR)).astype(f32)
    idx = prims.near(origin, BOX_RANGE)
    K_i = np.diag([scale, scale, 1.0]) @ K
    windows = pinhole_windows(prims, idx, c_from_g, K_i, (h_i, w_i))
    depth, prim, face = cast(origin, d_g, prims, windows, depth)
    on = prim >= 0
    ids = np.full((h_i, w_i), -1, dtype=np.int32)
    ids[on] = prims.obj[prim[on]]
    emit = None
    if on.any():
        # Shading is a function of (box, face) only: one table, one gather per pixel.
        on_idx = np.flatnonzero(on.ravel())
        p = prim.ravel()[on_idx]
        fc = face.ravel()[on_idx]
        used = np.unique(p)
        slot = np.zeros(len(prims), dtype=np.int64)
        slot[used] = np.arange(len(used))
        normals = world_normals(prims, np.repeat(used, 6), np.tile(np.arange(6), len(used))).reshape(-1, 6, 3)
        lit_sun = np.clip(normals @ world.sun, 0, 1)  # (U, 6)
        shade = 0.42 + 0.58 * lit_sun + 0.08 * (normals[..., 2] > 0.5)
        table = (prims.colour[used][:, None, :] * shade[..., None]).astype(f32)  # (U, 6, 3)
        colour = table[slot[p], fc]
        bld = (prims.kind[p] == BUILDING) & (fc < 4)  # building walls get a grid of glass panes
        if bld.any():
            pb, fb, ib = p[bld], fc[bld], on_idx[bld]
            rel = depth.ravel()[ib, None] * d_g.reshape(-1, 3)[ib]  # hit point relative to the camera
            oc = (origin - prims.centre[pb]).astype(f32)  # camera relative to the box centre
            yaw = prims.yaw[pb]
            cy, sy = np.cos(yaw).astype(f32), np.sin(yaw).astype(f32)
            lx, ly = rel[:, 0] + oc[:, 0], rel[:, 1] + oc[:, 1]
            along = np.where(fb // 2 == 0, -sy * lx + cy * ly, cy * lx + sy * ly) + f32(100)  # x faces span box y
            z = rel[:, 2] + f32(origin[2])
            fz, fa = np.mod(z, f32(3.3)) / f32(3.3), np.mod(along, f32(2.8)) / f32(2.8)
            top = f32(2) * prims.half[pb, 2].astype(f32) - f32(0.8)
            pane = (fz > 0.32) & (fz < 0.82) & (fa > 0.18) & (fa < 0.78) & (z > 2.0) & (z < top)
            glass = np.array([0.20, 0.26, 0.32], dtype=f32) * (0.8 + 0.3 * lit_sun[slot[pb], fb])[:, None].astype(f32)
            sub = colour[bld]
            sub[pane] = glass[pane]
            colour[bld] = sub
            if night:  # some windows are lit: a hash of the floor, the pane column and the building
                key = (np.floor(z / 3.3).astype(np.int64) * 131 + np.floor(along / 2.8).astype(np.int64) * 17 + pb * 7)
                lit = pane & (((key * 2654435761) >> 7) % 5 == 0)
                emit = np.zeros((h_i * w_i, 3), dtype=f32)
                emit[ib[lit]] = (0.95, 0.80, 0.50)
                emit = emit.reshape(h_i, w_i, 3)
        img.reshape(-1, 3)[on_idx] = colour

    # sky and haze
    hit_any = ground | on
    up = np.clip(d_g[..., 2] / ray_len * f32(3), 0, 1)[..., None]
    sky = NIGHT_SKY if night else (SKY_HORIZON * (1 - up) + SKY_ZENITH * up)
    img = np.where(hit_any[..., None], img, sky)
    pix_dist = np.where(hit_any, depth * ray_len, f32(FAR))
    haze = (f32(1) - np.exp(-pix_dist / f32(350)))[..., None] * hit_any[..., None]
    img = img * (1 - haze) + (NIGHT_SKY if night else SKY_HORIZON) * haze

    # -- night: headlights, lit windows ------------------------------------------------------------
    if night:
        g_from_e = world.global_from_ego(us)
        lamp = (g_from_e[:3, :3] @ np.array([3.8, 0.0, 0.7]) + g_from_e[:3, 3] - origin).astype(f32)
        fwd = g_from_e[:3, 0].astype(f32)
        vec = np.where(hit_any, depth, f32(FAR))[..., None] * d_g - lamp
        dd = np.sqrt(np.sum(vec * vec, axis=-1)) + f32(1e-3)
        cone = np.clip(((vec @ fwd) / dd - f32(0.82)) / f32(0.14), 0, 1) ** 2
        light = f32(0.06) + f32(2.8) * cone / (f32(1) + (dd / f32(9)) ** 2)
        img = np.where(hit_any[..., None], img * light[..., None], img)
        if emit is not None:
            img = img + emit

    # -- rain: dimmer, desaturated, blurred (internal resolution), then streaks at full resolution --
    if rain:
        lum = img @ np.array([0.299, 0.587, 0.114], dtype=f32)
        img = f32(0.82) * (f32(0.7) * img + f32(0.3) * lum[..., None]) + f32(0.04)
        img = cv2.GaussianBlur(img, (0, 0), max(1.3 * w_i / 1600.0, 0.6))
    if scale != 1.0:
        img = cv2.resize(img, (W, H), interpolation=cv2.INTER_LINEAR)
    if rain:
        streaks = np.zeros((H, W), dtype=f32)
        n_streaks = int(260 * W / 1600.0)
        x0 = rng.uniform(0, W, n_streaks)
        y0 = rng.uniform(-0.1 * H, H, n_streaks)
        length = rng.uniform(18, 60, n_streaks) * W / 1600.0
        ang = np.deg2rad(rng.uniform(76, 88, n_streaks))
        val = rng.uniform(0.12, 0.35, n_streaks)
        x1, y1 = x0 + length * np.cos(ang), y0 + length * np.sin(ang)
        for k in range(n_streaks):  # a few hundred short lines per image, drawn by cv2
            cv2.line(streaks, (int(x0[k]), int(y0[k])), (int(x1[k]), int(y1[k])), float(val[k]), 1, cv2.LINE_AA)
        streaks = cv2.GaussianBlur(streaks, (0, 0), 0.8)
        img += streaks[..., None] * f32(0.5 if night else 1.0)
    grain = _grain(W, H)
    oy, ox = rng.integers(0, 32, 2)
    amp = 0.022 if night else 0.007
    img += grain[oy:oy + H, ox:ox + W] * f32(amp)
    img *= f32(255)
    img += f32(0.5)
    np.clip(img, 0, 255, out=img)
    return cv2.cvtColor(img.astype(np.uint8), cv2.COLOR_RGB2BGR), ids, scale


def encode_jpeg(bgr: np.ndarray, quality: int) -> bytes:
    ok, buf = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise RuntimeError("JPEG encoding failed")
    return buf.tobytes()


def visibility_points(prims, actor_count: int) -> tuple[np.ndarray, np.ndarray]:
    """Sample points inside every actor's parts (8 per part, at half the part's half-extents)
    and their actor index: the points whose pixel shows the actor count as visible."""
    act = np.flatnonzero(prims.kind == ACTOR)
    if len(act) == 0:
        return np.zeros((0, 3)), np.zeros(0, dtype=np.int32)
    s = np.array([[sx, sy, sz] for sx in (-0.5, 0.5) for sy in (-0.5, 0.5) for sz in (-0.5, 0.5)])
    h = prims.half[act][:, None, :] * s[None]
    c, sn = np.cos(prims.yaw[act])[:, None], np.sin(prims.yaw[act])[:, None]
    pts = np.stack([
        prims.centre[act, None, 0] + c * h[..., 0] - sn * h[..., 1],
        prims.centre[act, None, 1] + sn * h[..., 0] + c * h[..., 1],
        prims.centre[act, None, 2] + h[..., 2],
    ], -1)
    owner = np.repeat(prims.obj[act], len(s))
    return pts.reshape(-1, 3), owner


def points_visible(points: np.ndarray, owner: np.ndarray, ids: np.ndarray, c_from_g: np.ndarray, K: np.ndarray,
                   scale: float) -> np.ndarray:
    """Which points land on a pixel of the id buffer that shows their own actor."""
    cam = points @ c_from_g[:3, :3].T + c_from_g[:3, 3]
    z = cam[:, 2]
    front = z > 0.1
    with np.errstate(divide="ignore", invalid="ignore"):
        u = (K[0, 0] * cam[:, 0] + K[0, 1] * cam[:, 1]) / z + K[0, 2]
        v = (K[1, 1] * cam[:, 1]) / z + K[1, 2]
    col = np.floor(np.where(front, u, -1) * scale).astype(np.int64)
    row = np.floor(np.where(front, v, -1) * scale).astype(np.int64)
    h, w = ids.shape
    ok = front & (col >= 0) & (col < w) & (row >= 0) & (row < h)
    vis = np.zeros(len(points), bool)
    vis[ok] = ids[row[ok], col[ok]] == owner[ok]
    return vis
