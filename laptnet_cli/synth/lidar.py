"""LIDAR_TOP sweeps: a 32-beam spinning LiDAR ray-cast against the scene (nuScenes .pcd.bin).

The beams span -30.67 .. +10.67 degrees of elevation like the HDL-32E of nuScenes, about 1084
azimuth steps per 20 Hz turn. Points are returned in the LIDAR_TOP frame as float32
(x, y, z, intensity, ring): range x direction, so the sensor frame needs no float64 round trip.
Intensity comes from the surface (paint markings and cones are bright, asphalt is dark) and the
angle of incidence. Rain drops returns (more with range), jitters ranges, darkens wet surfaces
and adds a few droplet returns near the sensor.
"""

from __future__ import annotations

import numpy as np

from laptnet_cli.conventions import LIDAR_CHANNEL
from laptnet_cli.geometry import invert_transform
from laptnet_cli.synth.layout import CARPARK, CROSSING, DRIVABLE, MARKING, PLAZA, TERRAIN, WALKWAY
from laptnet_cli.synth.raycast import cast, ground_hit, spherical_windows, world_normals

N_BEAMS = 32
ELEVATIONS = np.deg2rad(np.linspace(-30.67, 10.67, N_BEAMS))
MAX_RANGE = 80.0
GROUND_REFL = {TERRAIN: 12.0, DRIVABLE: 7.0, WALKWAY: 22.0, CROSSING: 70.0, CARPARK: 9.0, MARKING: 75.0, PLAZA: 18.0}
_GROUND_LUT = np.array([GROUND_REFL[k] for k in range(len(GROUND_REFL))], dtype=np.float32)


def beam_directions(n_az: int, az0: float) -> np.ndarray:
    """Unit ray directions (N_BEAMS, n_az, 3) in the LiDAR frame."""
    az = az0 + np.arange(n_az) * (2 * np.pi / n_az)
    ce, se = np.cos(ELEVATIONS)[:, None], np.sin(ELEVATIONS)[:, None]
    return np.stack([ce * np.cos(az), ce * np.sin(az), np.broadcast_to(se, (N_BEAMS, n_az))], -1)


def scan(world, us: int, rng: np.random.Generator, n_az: int = 1084) -> tuple[np.ndarray, np.ndarray]:
    """One sweep at timestamp ``us``: points (N, 5) float32 in the LIDAR_TOP frame, and the
    actor index hit by each point (-1 ground, -2 static structure, -3 rain clutter)."""
    g_from_l = world.global_from_sensor(LIDAR_CHANNEL, us)
    l_from_g = invert_transform(g_from_l)
    origin = g_from_l[:3, 3]
    az0 = float(rng.uniform(0, 2 * np.pi / n_az))
    dirs_l = beam_directions(n_az, az0)
    dirs_g = dirs_l @ g_from_l[:3, :3].T
    prims = world.prims_at(us)
    idx = prims.near(origin, MAX_RANGE)
    windows = spherical_windows(prims, idx, l_from_g, ELEVATIONS, az0, 2 * np.pi / n_az, n_az)
    depth = ground_hit(origin, dirs_g, MAX_RANGE)  # float64 like the beams
    depth, prim, face = cast(origin, dirs_g, prims, windows, depth)
    hit = np.isfinite(depth) & (depth < MAX_RANGE)

    # Surface reflectivity and incidence.
    pts_g = origin + depth[..., None] * dirs_g
    on_ground = hit & (prim < 0)
    refl = np.zeros(depth.shape, dtype=np.float32)
    cos_inc = np.ones(depth.shape, dtype=np.float32)
    if on_ground.any():
        labels = world.town.label_at(pts_g[on_ground, 0], pts_g[on_ground, 1])
        refl[on_ground] = _GROUND_LUT[labels]
        cos_inc[on_ground] = np.abs(dirs_g[on_ground, 2])
    on_box = hit & (prim >= 0)
    if on_box.any():
        refl[on_box] = prims.refl[prim[on_box]]
        n = world_normals(prims, prim[on_box], face[on_box])
        cos_inc[on_box] = np.abs(np.sum(n * dirs_g[on_box], axis=-1))
    obj = np.where(prim >= 0, prims.obj[np.maximum(prim, 0)], -1)

    rain = world.rain
    rng_keep = rng.random(depth.shape)
    if rain:
        drop = 0.12 + 0.45 * (np.minimum(depth, MAX_RANGE) / MAX_RANGE) ** 1.5
        hit &= rng_keep > drop
        refl *= 0.6  # wet surfaces return less
        sigma = 0.025 + 0.0006 * np.where(hit, depth, 0)
    else:
        hit &= rng_keep > 0.015  # a few random dropouts
        sigma = 0.008 + 0.0002 * np.where(hit, depth, 0)
    noisy_range = depth + rng.normal(0, 1, depth.shape) * sigma
    intensity = refl * (0.3 + 0.7 * cos_inc) * (1 + 0.15 * rng.normal(0, 1, depth.shape))
    intensity = np.clip(np.round(intensity), 0, 255)
    ring = np.broadcast_to(np.arange(N_BEAMS, dtype=np.float32)[:, None], depth.shape)

    # Firing order: azimuth by azimuth, all beams of a column together.
    hit_t = hit.T
    r = noisy_range.T[hit_t]
    xyz = dirs_l.transpose(1, 0, 2)[hit_t] * r[:, None]
    cols = [xyz, intensity.T[hit_t][:, None], ring.T[hit_t][:, None]]
    points = np.concatenate(cols, axis=1).astype(np.float32)
    ids = obj.T[hit_t].astype(np.int32)
    if rain:  # droplets: weak returns 1-6 m away in random directions
        n = int(rng.integers(80, 200))
        beams = rng.integers(0, N_BEAMS, n)
        az = rng.uniform(0, 2 * np.pi, n)
        rr = rng.uniform(1.0, 6.0, n)
        ce = np.cos(ELEVATIONS[beams])
        d = np.stack([ce * np.cos(az), ce * np.sin(az), np.sin(ELEVATIONS[beams])], -1) * rr[:, None]
        drops = np.column_stack([d, rng.uniform(0, 4, n).round(), beams]).astype(np.float32)
        points = np.concatenate([points, drops])
        ids = np.concatenate([ids, np.full(n, -3, np.int32)])
    return points, ids
