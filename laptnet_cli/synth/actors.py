"""What moves and what stands in a scene: the ego route, vehicles, pedestrians, cones, barriers.

Every actor follows a polyline path with an arc-length law ``s(t)``; static actors have a
one-point path. Vehicles drive in their lane (left-hand traffic in Singapore, right-hand in
Boston) on random routes through the street grid; pedestrians walk around blocks on the
walkways or cross at zebra crossings; parked cars fill kerb slots and car-park bays. Actors whose
track would come too close to the ego or to another actor at any LiDAR time are rejected, so
boxes never interpenetrate and no sensor sits inside a box.

Each actor is drawn as a few yaw-only boxes ("parts") inside its annotation box, so that
vehicles have a chassis, a body and a glass cabin and pedestrians have legs and a torso.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from laptnet_cli.synth.layout import LANE_OFFSET, Town

# category: (mean [w, l, h], relative jitter)
SIZES = {
    "vehicle.car": ((1.95, 4.6, 1.65), 0.08),
    "vehicle.truck": ((2.5, 7.2, 3.1), 0.08),
    "vehicle.bus.rigid": ((2.9, 11.0, 3.4), 0.05),
    "vehicle.construction": ((2.8, 6.3, 3.1), 0.08),
    "vehicle.motorcycle": ((0.8, 2.1, 1.45), 0.05),
    "vehicle.bicycle": ((0.6, 1.75, 1.25), 0.05),
    "human.pedestrian.adult": ((0.65, 0.72, 1.75), 0.06),
    "human.pedestrian.child": ((0.5, 0.5, 1.2), 0.08),
    "human.pedestrian.construction_worker": ((0.7, 0.72, 1.8), 0.05),
    "movable_object.trafficcone": ((0.42, 0.42, 0.78), 0.05),
    "movable_object.barrier": ((2.3, 0.55, 1.0), 0.05),
    "movable_object.pushable_pullable": ((0.6, 0.7, 1.1), 0.05),
}

# Colours (RGB 0..1) and LiDAR reflectivity of parts.
VEHICLE_PAINTS = np.array([
    [0.92, 0.92, 0.92], [0.75, 0.76, 0.78], [0.12, 0.12, 0.13], [0.70, 0.10, 0.10], [0.12, 0.25, 0.60],
    [0.45, 0.46, 0.48], [0.85, 0.75, 0.20], [0.20, 0.45, 0.25],
])
CLOTHES = np.array([
    [0.15, 0.15, 0.2], [0.6, 0.1, 0.1], [0.2, 0.3, 0.6], [0.8, 0.8, 0.75], [0.3, 0.5, 0.3], [0.6, 0.45, 0.3],
])
GLASS = np.array([0.10, 0.13, 0.17])
TYRE = np.array([0.06, 0.06, 0.06])
HIVIS = np.array([0.95, 0.75, 0.05])
CONE = np.array([0.98, 0.40, 0.05])


@dataclass
class Path:
    """A polyline with cumulative arc length; ``at(s)`` gives positions and headings."""

    xy: np.ndarray  # (N, 2)
    closed: bool = False

    def __post_init__(self):
        seg = np.diff(self.xy, axis=0)
        self.cum = np.concatenate([[0.0], np.cumsum(np.hypot(seg[:, 0], seg[:, 1]))])
        if len(seg):
            yaw = np.unwrap(np.arctan2(seg[:, 1], seg[:, 0]))
            self.node_yaw = np.concatenate([yaw[:1], (yaw[:-1] + yaw[1:]) / 2, yaw[-1:]])
            if self.closed and len(seg) >= 2:
                # the seam vertex (first = last point) is a corner like any other: average the
                # last and first segments there, keeping the unwrapped turn count at the end
                turns = 2 * np.pi * np.round((yaw[-1] - yaw[0]) / (2 * np.pi))
                seam = (yaw[0] + yaw[-1] - turns) / 2
                self.node_yaw[0], self.node_yaw[-1] = seam, seam + turns
        else:
            self.node_yaw = np.zeros(1)

    @property
    def length(self) -> float:
        return float(self.cum[-1])

    def at(self, s) -> tuple[np.ndarray, np.ndarray]:
        s = np.asarray(s, dtype=np.float64)
        if self.closed and self.length > 0:
            s = np.mod(s, self.length)
        s = np.clip(s, 0, self.length)
        x = np.interp(s, self.cum, self.xy[:, 0])
        y = np.interp(s, self.cum, self.xy[:, 1])
        yaw = np.interp(s, self.cum, self.node_yaw)
        return np.stack([x, y], -1), yaw


@dataclass
class Actor:
    """One instance: category, size [w, l, h], path and motion law, parts for drawing."""

    category: str
    size: np.ndarray  # (3,) w, l, h
    path: Path
    s0: float = 0.0
    speed: float = 0.0
    wait: float = 0.0  # seconds standing before starting to move
    reverse: bool = False  # walking a closed ring backwards
    yaw_offset: float = 0.0  # heading relative to the path tangent (parked cars may face either way)
    lateral: float = 0.0  # offset to the left of the path, metres
    parked: bool = False
    parts: np.ndarray = None  # (P, 10): cx, cy, cz, hl, hw, hh (object frame), r, g, b, reflectivity

    def arc(self, t) -> np.ndarray:
        t = np.asarray(t, dtype=np.float64)
        moved = self.speed * np.maximum(t - self.wait, 0.0)
        return self.s0 - moved if self.reverse else self.s0 + moved

    def state(self, t) -> tuple[np.ndarray, np.ndarray]:
        """Box centre x, y (T, 2) and yaw (T,) at scene times ``t`` (seconds)."""
        xy, yaw = self.path.at(self.arc(t))
        if self.reverse:
            yaw = yaw + np.pi
        if self.lateral:
            yaw_path = yaw - (np.pi if self.reverse else 0.0)
            left = np.stack([-np.sin(yaw_path), np.cos(yaw_path)], -1)
            xy = xy + self.lateral * left
        return xy, yaw + self.yaw_offset

    def moving(self, t) -> np.ndarray:
        t = np.asarray(t, dtype=np.float64)
        end = self.path.length if not self.path.closed else np.inf
        s = self.arc(t)
        inside = (s > 0) & (s < end) if not self.path.closed else np.ones(np.shape(t), bool)
        return (self.speed > 0) & (t >= self.wait) & inside

    @property
    def group(self) -> str:
        return self.category.split(".")[0]


def _parts(category: str, size: np.ndarray, rng: np.random.Generator, parked: bool = False) -> np.ndarray:
    """Drawing parts of an actor inside its box (object frame: x along length, z up from 0)."""
    w, ln, h = size
    rows = []

    def part(cx, cy, z0, z1, hl, hw, colour, refl):
        rows.append([cx, cy, (z0 + z1) / 2, hl, hw, (z1 - z0) / 2, *colour, refl])

    if category in ("vehicle.car",):
        paint = VEHICLE_PAINTS[rng.integers(len(VEHICLE_PAINTS))]
        part(0, 0, 0.0, 0.22 * h, 0.42 * ln, 0.46 * w, TYRE, 8)
        part(0, 0, 0.22 * h, 0.6 * h, 0.5 * ln, 0.5 * w, paint, 35)
        part(-0.06 * ln, 0, 0.6 * h, h, 0.27 * ln, 0.45 * w, GLASS * 0.6 + paint * 0.4, 12)
    elif category in ("vehicle.truck", "vehicle.construction"):
        paint = VEHICLE_PAINTS[rng.integers(len(VEHICLE_PAINTS))] if category == "vehicle.truck" else HIVIS
        part(0, 0, 0.0, 0.16 * h, 0.45 * ln, 0.46 * w, TYRE, 8)
        part(0.39 * ln, 0, 0.16 * h, 0.78 * h, 0.11 * ln, 0.5 * w, paint, 30)  # cab
        part(0.39 * ln, 0, 0.78 * h, 0.92 * h, 0.1 * ln, 0.47 * w, GLASS, 10)
        part(-0.11 * ln, 0, 0.16 * h, h, 0.39 * ln, 0.5 * w, np.array([0.8, 0.8, 0.78]) * 0.7 + paint * 0.3, 40)
    elif category == "vehicle.bus.rigid":
        paint = np.array([[0.8, 0.15, 0.1], [0.95, 0.95, 0.92], [0.1, 0.5, 0.3]])[rng.integers(3)]
        part(0, 0, 0.0, 0.12 * h, 0.46 * ln, 0.46 * w, TYRE, 8)
        part(0, 0, 0.12 * h, 0.45 * h, 0.5 * ln, 0.5 * w, paint, 35)
        part(0, 0, 0.45 * h, 0.8 * h, 0.49 * ln, 0.49 * w, GLASS, 12)
        part(0, 0, 0.8 * h, h, 0.5 * ln, 0.5 * w, paint, 35)
    elif category in ("vehicle.motorcycle", "vehicle.bicycle"):
        frame = VEHICLE_PAINTS[rng.integers(len(VEHICLE_PAINTS))]
        if parked:
            part(0, 0, 0.0, 0.75 * h, 0.5 * ln, 0.3 * w, frame, 25)
        else:
            part(0, 0, 0.0, 0.55 * h, 0.5 * ln, 0.3 * w, frame, 25)
            rider = CLOTHES[rng.integers(len(CLOTHES))]
            part(-0.05 * ln, 0, 0.55 * h, h, 0.18 * ln, 0.5 * w, rider, 15)
    elif category.startswith("human."):
        top = HIVIS if "construction" in category else CLOTHES[rng.integers(len(CLOTHES))]
        legs = CLOTHES[rng.integers(len(CLOTHES))] * 0.7
        part(0, 0, 0.0, 0.48 * h, 0.3 * ln, 0.36 * w, legs, 12)
        part(0, 0, 0.48 * h, 0.86 * h, 0.42 * ln, 0.5 * w, top, 15)
        part(0, 0, 0.86 * h, h, 0.22 * ln, 0.22 * w, np.array([0.75, 0.58, 0.45]), 10)
    elif category == "movable_object.trafficcone":
        part(0, 0, 0.0, 0.07 * h, 0.5 * ln, 0.5 * w, CONE * 0.6, 40)
        part(0, 0, 0.07 * h, h, 0.26 * ln, 0.26 * w, CONE, 110)
    elif category == "movable_object.barrier":
        part(0, 0, 0.0, h, 0.5 * ln, 0.5 * w, np.array([0.95, 0.95, 0.9]) if rng.random() < 0.5 else CONE, 70)
    else:  # pushable_pullable: a wheelie bin
        part(0, 0, 0.0, h, 0.5 * ln, 0.5 * w, np.array([0.15, 0.35, 0.2]), 20)
    return np.asarray(rows, dtype=np.float64)


def _make(category, rng, path, **kw) -> Actor:
    mean, jit = SIZES[category]
    size = np.asarray(mean) * (1 + rng.normal(0, jit, 3).clip(-2.5 * jit, 2.5 * jit))
    actor = Actor(category=category, size=size, path=path, **kw)
    actor.parts = _parts(category, size, rng, parked=kw.get("parked", False))
    return actor


# -- routes on the street grid ------------------------------------------------------------------
def lane_route(town: Town, rng: np.random.Generator, length: float, start=None) -> Path:
    """A random drive through the grid in the correct lane, corners rounded; >= ``length`` m."""
    nu, nv = town.grid_shape
    if start is None:
        start = (int(rng.integers(1, nu - 1)), int(rng.integers(1, nv - 1)))  # start inside the town
    node = start
    dirs = [(1, 0), (-1, 0), (0, 1), (0, -1)]
    options = [d for d in dirs if 0 <= node[0] + d[0] < nu and 0 <= node[1] + d[1] < nv]
    heading = options[rng.integers(len(options))]
    nodes = [node]
    total = 0.0
    while total < length + 80.0:
        nxt = (node[0] + heading[0], node[1] + heading[1])
        total += float(np.linalg.norm(town.node_uv(*nxt) - town.node_uv(*node)))
        nodes.append(nxt)
        node = nxt
        options = [d for d in dirs if d != (-heading[0], -heading[1])
                   and 0 <= node[0] + d[0] < nu and 0 <= node[1] + d[1] < nv]
        weights = np.array([3.0 if d == heading else 1.0 for d in options])
        heading = options[rng.choice(len(options), p=weights / weights.sum())]
    uv = np.array([town.node_uv(*n) for n in nodes])
    side = 1.0 if town.left_hand else -1.0
    seg = np.diff(uv, axis=0)
    seg /= np.linalg.norm(seg, axis=1, keepdims=True)
    normals = np.stack([-seg[:, 1], seg[:, 0]], -1) * side * LANE_OFFSET
    pts = [uv[0] + normals[0]]
    for k in range(1, len(uv) - 1):
        n1, n2, d1, d2 = normals[k - 1], normals[k], seg[k - 1], seg[k]
        if np.dot(d1, d2) > 0.99:
            continue
        corner = uv[k] + n1 + n2  # perpendicular streets: both offsets add up
        radius = 7.0
        a, b = corner - d1 * radius, corner + d2 * radius
        tt = np.linspace(0, 1, 9)[:, None]
        pts.extend(list((1 - tt) ** 2 * a + 2 * tt * (1 - tt) * corner + tt**2 * b))
    pts.append(uv[-1] + normals[-1])
    dense = _resample(np.asarray(pts), 0.5)
    return Path(town.to_global(dense))


def _resample(pts: np.ndarray, step: float) -> np.ndarray:
    seg = np.hypot(*np.diff(pts, axis=0).T)
    keep = np.concatenate([[True], seg > 1e-9])
    pts = pts[keep]
    cum = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(pts, axis=0).T))])
    s = np.arange(0.0, cum[-1], step)
    s = np.append(s, cum[-1])
    return np.stack([np.interp(s, cum, pts[:, 0]), np.interp(s, cum, pts[:, 1])], -1)


# -- the ego --------------------------------------------------------------------------------------
@dataclass
class Ego:
    path: Path
    s0: float
    speed: float
    wobble: float  # relative speed modulation
    phase: np.ndarray  # (3,) phases of the speed, pitch and roll wobbles

    def arc(self, t):
        t = np.asarray(t, dtype=np.float64)
        w = 0.45
        return (self.s0 + self.speed * t
                + self.wobble * self.speed / w * (np.sin(w * t + self.phase[0]) - np.sin(self.phase[0])))

    def pose(self, t):
        """Ego x, y (T, 2), yaw, pitch, roll (T,) at scene times t (seconds). z is 0 (2-D localisation)."""
        t = np.asarray(t, dtype=np.float64)
        xy, yaw = self.path.at(self.arc(t))
        pitch = 0.006 * np.sin(1.3 * t + self.phase[1])
        roll = 0.004 * np.sin(0.9 * t + self.phase[2])
        return xy, yaw, pitch, roll


def make_ego(town: Town, rng: np.random.Generator, duration: float) -> Ego:
    speed = rng.uniform(4.5, 9.5)
    path = lane_route(town, rng, speed * 1.3 * duration + 40.0)
    return Ego(path=path, s0=rng.uniform(15.0, 35.0), speed=speed, wobble=rng.uniform(0.05, 0.2),
               phase=rng.uniform(0, 2 * np.pi, 3))


# -- populating a scene ---------------------------------------------------------------------------
def _overlap(ca, ya, ha, cb, yb, hb, margin: float) -> bool:
    """Whether two yaw-only rectangles (centres (T, 2), yaws (T,), half sizes (len, wid)) come
    within ``margin`` of each other at any time: the separating-axis test, vectorised over T."""
    ca, cb = np.atleast_2d(ca), np.atleast_2d(cb)
    d = cb - ca
    if np.min(np.hypot(d[:, 0], d[:, 1])) > np.hypot(*ha) + np.hypot(*hb) + margin:
        return False
    ya, yb = np.broadcast_to(ya, len(d)), np.broadcast_to(yb, len(d))
    ua = np.stack([np.cos(ya), np.sin(ya)], -1)
    va = np.stack([-ua[:, 1], ua[:, 0]], -1)
    ub = np.stack([np.cos(yb), np.sin(yb)], -1)
    vb = np.stack([-ub[:, 1], ub[:, 0]], -1)
    separated = np.zeros(len(d), bool)
    for axis in (ua, va, ub, vb):
        def dot(a, axis=axis):
            return np.abs(np.sum(a * axis, axis=1))

        ra = ha[0] * dot(ua) + ha[1] * dot(va)
        rb = hb[0] * dot(ub) + hb[1] * dot(vb)
        separated |= dot(d) > ra + rb + margin
    return not bool(np.all(separated))


EGO_HALF = (2.45, 0.98)  # half length / width of the ego body
EGO_CENTRE = 1.45  # metres ahead of the rear axle (the ego origin)


def populate(town: Town, ego: Ego, rng: np.random.Generator, times: np.ndarray) -> list[Actor]:
    """Place the actors of one scene around the ego's drive. ``times``: LiDAR times (s) for the
    clearance checks."""
    ego_xy, ego_yaw = ego.pose(times)[:2]
    ego_c = ego_xy + EGO_CENTRE * np.stack([np.cos(ego_yaw), np.sin(ego_yaw)], -1)
    centre = ego_xy.mean(axis=0)
    actors: list[Actor] = []
    tracks: list[tuple] = []  # (centres over times, yaws, half sizes)

    def accept(actor, ego_margin=1.0, margin=0.3):
        xy_t, yaw_t = actor.state(times)
        half = (actor.size[1] / 2, actor.size[0] / 2)
        if _overlap(ego_c, ego_yaw, EGO_HALF, xy_t, yaw_t, half, ego_margin):
            return False
        if any(_overlap(xy_t, yaw_t, half, c, y, h, margin) for c, y, h in tracks):
            return False
        actors.append(actor)
        tracks.append((xy_t, yaw_t, half))
        return True

    def near(pts, r):
        return np.hypot(*(pts[:, :2] - centre).T) < r

    # Construction zone: a run of kerb slots with cones, barriers, a worker and a machine.
    slots = town.kerb_slots
    taken = np.zeros(len(slots), bool)
    cand = np.flatnonzero(near(slots, 70.0))
    if len(cand) and rng.random() < 0.6:
        k = int(cand[rng.integers(len(cand))])
        run = [j for j in range(k, min(k + 4, len(slots))) if slots[j, 3] == slots[k, 3] and slots[j, 4] == slots[k, 4]]
        taken[run] = True
        yaw = slots[k, 2]
        fwd = np.array([np.cos(yaw), np.sin(yaw)])
        for j in sorted({run[0], run[-1]}):
            for d in (-2.5, 0.0, 2.5):
                cone = _make("movable_object.trafficcone", rng, Path(np.array([slots[j, :2] + fwd * d])))
                accept(cone, ego_margin=0.3)
        accept(_make("movable_object.barrier", rng, Path(np.array([slots[run[0], :2] - fwd * 3.6])), yaw_offset=yaw),
               ego_margin=0.3)
        if len(run) >= 3:
            mid = (slots[run[1], :2] + slots[run[-2], :2]) / 2
            machine = _make("vehicle.construction", rng, Path(np.array([mid])), parked=True, yaw_offset=yaw)
            accept(machine, ego_margin=0.5)
            accept(_make("human.pedestrian.construction_worker", rng, Path(np.array([slots[run[-1], :2] + fwd * 3.8])),
                         yaw_offset=yaw + np.pi), ego_margin=0.3)

    # Parked cars in kerb slots near the drive.
    for j in np.flatnonzero(near(slots, 95.0) & ~taken):
        if rng.random() > 0.42:
            continue
        x, y, yaw, _, lat = slots[j]
        faces = (lat > 0) == town.left_hand  # parked with the traffic on that side of the street
        cat = "vehicle.car" if rng.random() < 0.9 else "vehicle.motorcycle"
        accept(_make(cat, rng, Path(np.array([[x, y]])), yaw_offset=(yaw if faces else yaw + np.pi), parked=True),
               ego_margin=0.3)

    # Car park bays.
    bays = town.carpark_slots
    for j in np.flatnonzero(near(bays, 110.0)) if len(bays) else []:
        if rng.random() > 0.6:
            continue
        x, y, yaw = bays[j]
        flip = np.pi if rng.random() < 0.5 else 0  # drawn before _make draws, as the arguments were
        accept(_make("vehicle.car", rng, Path(np.array([[x, y]])), yaw_offset=yaw + flip, parked=True), ego_margin=0.3)

    # Moving traffic on random routes starting near the drive.
    nu, nv = town.grid_shape
    node_xy = np.array([[*town.to_global(town.node_uv(i, j))] for i in range(nu) for j in range(nv)])
    node_ids = [(i, j) for i in range(nu) for j in range(nv)]
    close_nodes = [node_ids[k] for k in np.flatnonzero(np.hypot(*(node_xy - centre).T) < 140.0)] or node_ids
    want, tries = int(rng.integers(6, 12)), 0
    n_moving = 0
    while n_moving < want and tries < 60:
        tries += 1
        r = rng.random()
        cat = ("vehicle.car" if r < 0.72 else "vehicle.truck" if r < 0.82 else "vehicle.bus.rigid" if r < 0.9
               else "vehicle.motorcycle")
        path = lane_route(town, rng, 200.0, start=close_nodes[rng.integers(len(close_nodes))])
        speed = rng.uniform(3.0, 11.0)
        wait = rng.uniform(0, 3.0) if rng.random() < 0.25 else 0.0
        actor = _make(cat, rng, path, s0=rng.uniform(10.0, 80.0), speed=speed, wait=wait)
        n_moving += accept(actor, ego_margin=1.5, margin=0.8)

    # Pedestrians on walkway rings near the drive, some standing; a few on zebra crossings.
    rings = [r for r in town.walk_rings if np.min(np.hypot(*(r - centre).T)) < 80.0]
    want, tries, n_peds = int(rng.integers(12, 26)), 0, 0
    half = max(0.05, town.walk_width / 2 - 1.4)
    while rings and n_peds < want and tries < 80:
        tries += 1
        ring = Path(rings[rng.integers(len(rings))], closed=True)
        cat = "human.pedestrian.adult" if rng.random() < 0.85 else "human.pedestrian.child"
        standing = rng.random() < 0.3
        actor = _make(cat, rng, ring, s0=rng.uniform(0, ring.length), speed=0.0 if standing else rng.uniform(0.9, 1.6),
                      reverse=bool(rng.random() < 0.5), lateral=rng.uniform(-half, half))
        n_peds += accept(actor, ego_margin=0.5, margin=0.05)
    crossings = [c for c in town.crossings if np.hypot(*(c[0] - centre)) < 70.0]
    for a, b in crossings[: int(rng.integers(0, 4))]:
        if rng.random() < 0.5:
            a, b = b, a
        path = Path(np.array([a, b]))
        actor = _make("human.pedestrian.adult", rng, path, speed=rng.uniform(1.0, 1.5), wait=rng.uniform(0, 2.0))
        accept(actor, ego_margin=1.0)

    # Street furniture on the walkways: bins and parked bicycles at the building side.
    for ring_xy in rings[:6]:
        ring = Path(ring_xy, closed=True)
        for _ in range(int(rng.integers(0, 3))):
            cat = "movable_object.pushable_pullable" if rng.random() < 0.6 else "vehicle.bicycle"
            actor = _make(cat, rng, ring, s0=rng.uniform(0, ring.length), lateral=town.walk_width / 2 - 0.45,
                          parked=True, yaw_offset=0.0)
            accept(actor, ego_margin=0.3, margin=0.05)
    return actors


ATTRIBUTES = (
    "vehicle.moving", "vehicle.stopped", "vehicle.parked", "cycle.with_rider", "cycle.without_rider",
    "pedestrian.sitting_lying_down", "pedestrian.standing", "pedestrian.moving",
)


def attribute_of(actor: Actor, moving: bool) -> str | None:
    """The nuScenes attribute name of an actor in one sample."""
    if actor.category in ("vehicle.bicycle", "vehicle.motorcycle"):
        return "cycle.with_rider" if not actor.parked else "cycle.without_rider"
    if actor.group == "vehicle":
        return "vehicle.parked" if actor.parked else ("vehicle.moving" if moving else "vehicle.stopped")
    if actor.group == "human":
        return "pedestrian.moving" if moving else "pedestrian.standing"
    return None
