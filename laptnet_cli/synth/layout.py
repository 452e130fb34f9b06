"""The procedural town of one location: street grid, map layers, buildings, a label raster.

A town is a grid of streets in its own (u, v) frame, rotated and placed in the global frame of
one of the four real nuScenes locations (the devkit only knows those names). The drivable area
is the union of the street strips with concave corners rounded, so the blocks between streets
are its holes; every block is ringed by a walkway; some intersections get zebra crossings; one
block is a car park and the others hold buildings. The same geometry feeds three consumers:
the map-expansion JSON (``map_expansion``), the ground-label raster the renderer and the LiDAR
look up, and the parking slots / walkway paths that ``actors`` places objects on.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np
import shapely
from shapely import affinity
from shapely.geometry import LineString, MultiPolygon, Polygon, box
from shapely.geometry.polygon import orient

#: The four real locations (NuScenesMap refuses any other name) and the semantic-prior png hash
#: that the real map.json uses as token and file name for each.
LOCATIONS = {
    "singapore-onenorth": "53992ee3023e5494b90c316c183be829",
    "singapore-hollandvillage": "37819e65e09e5547b8a3ceaefba56bb2",
    "singapore-queenstown": "93406b464a165eaba6d9de76ca09f5da",
    "boston-seaport": "36092f0b03a857c6a3403e25b4b7aab3",
}
#: The devkit's hard-coded map extents in metres (used when get_map_mask gets no patch).
CANVAS_EDGE = {
    "singapore-onenorth": (1585.6, 2025.0),
    "singapore-hollandvillage": (2808.3, 2922.9),
    "singapore-queenstown": (3228.6, 3687.1),
    "boston-seaport": (2979.5, 2118.1),
}

# Ground labels of the raster (index into the renderer's palette and the LiDAR's intensity table).
TERRAIN, DRIVABLE, WALKWAY, CROSSING, CARPARK, MARKING, PLAZA = range(7)

LANE_OFFSET = 1.75  # lane centre from the street centre line, metres
LANE_DIVIDER_OFFSET = 3.5  # the line between the driving lane and the kerb-side parking lane, metres
DIVIDER_NODE_STEP = 10.0  # metres at most between the nodes of a divider line
RASTER_RES = 0.1  # metres per raster pixel


@dataclass
class Town:
    """Everything static about one location, in global metres (x east, y north)."""

    location: str
    origin: np.ndarray  # (2,) global position of the town's (u, v) origin
    angle: float  # rotation of the town frame about +z, radians
    left_hand: bool  # Singapore drives on the left
    U: np.ndarray  # street centre lines u = U[i] (local), half widths HU[i]
    V: np.ndarray
    HU: np.ndarray
    HV: np.ndarray
    layers: dict  # layer name -> list of shapely Polygons (global)
    buildings: np.ndarray  # (B, 7): cx, cy, half_len, half_wid, height, yaw, colour index
    poles: np.ndarray  # (P, 2) global positions of street poles
    kerb_slots: np.ndarray  # (K, 5): x, y, yaw, street id, lateral side (+1 left of yaw, -1 right)
    carpark_slots: np.ndarray  # (C, 3): x, y, yaw
    walk_rings: list  # list of (N, 2) closed global polylines along walkway centres
    crossings: list  # list of ((2,), (2,)) end points of crossing paths (walkway to walkway)
    #: line layer -> list of (segment index, (N, 2) global polyline): road dividers on the street
    #: centre lines, lane dividers between each driving lane and its parking lane
    lines: dict = field(default_factory=dict)
    raster: np.ndarray = field(repr=False, default=None)  # (H, W) uint8 ground labels
    raster_origin: np.ndarray = None  # global (x, y) of raster pixel (0, 0)'s corner

    # -- frames ------------------------------------------------------------------------------
    def to_global(self, uv) -> np.ndarray:
        """Town-local (u, v) -> global (x, y); vectorised over (..., 2)."""
        c, s = np.cos(self.angle), np.sin(self.angle)
        uv = np.asarray(uv, dtype=np.float64)
        return np.stack([c * uv[..., 0] - s * uv[..., 1], s * uv[..., 0] + c * uv[..., 1]], -1) + self.origin

    def geom_to_global(self, geom):
        geom = affinity.rotate(geom, self.angle, origin=(0, 0), use_radians=True)
        return affinity.translate(geom, *self.origin)

    def label_at(self, x, y) -> np.ndarray:
        """Ground label of global points (arrays); TERRAIN outside the raster."""
        return self.label_at_offset(np.asarray(x) - self.raster_origin[0], np.asarray(y) - self.raster_origin[1])

    def label_at_offset(self, dx, dy) -> np.ndarray:
        """Ground label at metres ``(dx, dy)`` from the raster origin (any float dtype: the camera
        passes float32 offsets it also uses for texture); TERRAIN outside the raster."""
        col = np.floor(dx / dx.dtype.type(RASTER_RES)).astype(np.int64)
        row = np.floor(dy / dy.dtype.type(RASTER_RES)).astype(np.int64)
        h, w = self.raster.shape
        ok = (col >= 0) & (col < w) & (row >= 0) & (row < h)
        out = np.zeros(np.shape(col), dtype=np.uint8)
        out[ok] = self.raster[row[ok], col[ok]]
        return out

    # -- the street graph ----------------------------------------------------------------------
    @property
    def grid_shape(self) -> tuple[int, int]:
        return len(self.U), len(self.V)

    def node_uv(self, i: int, j: int) -> np.ndarray:
        return np.array([self.U[i], self.V[j]])


def _street_rects(U, V, HU, HV, ext):
    """Local strips of every street: vertical lines u = U[i] and horizontal v = V[j]."""
    rects = []
    for u, hw in zip(U, HU, strict=True):
        rects.append(box(u - hw, V[0] - ext, u + hw, V[-1] + ext))
    for v, hw in zip(V, HV, strict=True):
        rects.append(box(U[0] - ext, v - hw, U[-1] + ext, v + hw))
    return rects


def _polygons(geom) -> list[Polygon]:
    if isinstance(geom, Polygon):
        return [] if geom.is_empty else [geom]
    if isinstance(geom, MultiPolygon):
        return [g for g in geom.geoms if not g.is_empty]
    return [g for g in getattr(geom, "geoms", []) if isinstance(g, Polygon) and not g.is_empty]


def build_town(location: str, rng: np.random.Generator) -> Town:
    """Lay out the town of ``location`` from ``rng`` (deterministic for a given generator state)."""
    nu, nv = 5, 5  # street lines per direction -> 4 x 4 blocks
    U = np.concatenate([[0.0], np.cumsum(rng.uniform(62, 88, nu - 1))])
    V = np.concatenate([[0.0], np.cumsum(rng.uniform(62, 88, nv - 1))])
    HU = rng.choice([5.5, 5.5, 6.5, 7.5], nu)
    HV = rng.choice([5.5, 5.5, 6.5, 7.5], nv)
    ext = 45.0  # streets run on past the outer ring before the town ends
    walk_w = rng.uniform(3.0, 4.0)
    fillet = 5.0

    angle = float(rng.uniform(-0.6, 0.6))
    edge = np.array(CANVAS_EDGE[location])
    centre_uv = np.array([U[-1] / 2, V[-1] / 2])
    c, s = np.cos(angle), np.sin(angle)
    centre_rot = np.array([c * centre_uv[0] - s * centre_uv[1], s * centre_uv[0] + c * centre_uv[1]])
    # Place the town somewhere inside the location's real extent, well away from its edges.
    target = edge * np.array([rng.uniform(0.35, 0.6), rng.uniform(0.35, 0.6)])
    origin = target - centre_rot
    town = Town(
        location=location, origin=origin, angle=angle, left_hand=location.startswith("singapore"),
        U=U, V=V, HU=HU, HV=HV, layers={}, buildings=None, poles=None, kerb_slots=None,
        carpark_slots=None, walk_rings=[], crossings=[],
    )

    # Drivable area: union of strips, concave corners rounded (closing), blocks become holes.
    streets = shapely.unary_union(_street_rects(U, V, HU, HV, ext))
    drivable = streets.buffer(fillet, quad_segs=4, join_style="round").buffer(-fillet, quad_segs=4, join_style="round")
    drivable = shapely.make_valid(shapely.set_precision(drivable, 1e-3))
    drivable_polys = [orient(p) for p in _polygons(drivable)]
    blocks = []
    for poly in drivable_polys:
        for ring in poly.interiors:
            blocks.append(orient(Polygon(ring)))
    blocks.sort(key=lambda b: (round(b.centroid.x, 3), round(b.centroid.y, 3)))

    # Walkways: a ring inside every block, and a strip outside the outer kerb.
    walkways = []
    for blk in blocks:
        ring = blk.difference(blk.buffer(-walk_w, quad_segs=4, join_style="mitre"))
        walkways.extend(_polygons(ring))
    outer = Polygon(drivable_polys[0].exterior)
    walkways.extend(_polygons(outer.buffer(walk_w, quad_segs=4, join_style="mitre").difference(outer)))

    # Walkway centre lines for pedestrians (closed rings around each block).
    for blk in blocks:
        mid = blk.buffer(-walk_w / 2, quad_segs=4, join_style="mitre")
        for p in _polygons(mid):
            town.walk_rings.append(np.asarray(orient(p).exterior.coords))  # CCW: the block is on the left

    # Car park: one block's interior; buildings in the others.
    car_block = int(rng.integers(len(blocks)))
    carparks, buildings, plazas = [], [], []
    kerb_gap = walk_w + 1.2
    for b_idx, blk in enumerate(blocks):
        inner = blk.buffer(-kerb_gap, join_style="mitre")
        if inner.is_empty:
            continue
        u0, v0, u1, v1 = inner.bounds
        if b_idx == car_block:
            carparks.append(orient(box(u0, v0, u1, v1)))
            continue
        plazas.append(box(u0, v0, u1, v1))
        nlu = max(1, int(round((u1 - u0) / rng.uniform(16, 24))))
        nlv = max(1, int(round((v1 - v0) / rng.uniform(16, 24))))
        du, dv = (u1 - u0) / nlu, (v1 - v0) / nlv
        for a in range(nlu):
            for bb in range(nlv):
                if 0 < a < nlu - 1 and 0 < bb < nlv - 1:
                    continue  # inner lots are hidden behind the perimeter ones
                if rng.random() < 0.12:
                    continue  # an empty lot (a plaza) now and then
                gap = rng.uniform(0.8, 2.5)
                cu, cv = u0 + (a + 0.5) * du, v0 + (bb + 0.5) * dv
                height = rng.uniform(6, 16) if rng.random() < 0.6 else rng.uniform(16, 40)
                buildings.append([cu, cv, du / 2 - gap, dv / 2 - gap, height, int(rng.integers(6))])

    # A frame of buildings outside the outer walkway, so that the town does not end in a field.
    town_box = box(U[0] - ext - 22, V[0] - ext - 22, U[-1] + ext + 22, V[-1] + ext + 22)
    kept_clear = outer.buffer(kerb_gap, join_style="mitre")
    for piece in _polygons(town_box.difference(kept_clear)):
        u0, v0, u1, v1 = piece.bounds
        for cu in np.arange(u0 + 8.0, u1 - 7.0, 16.0):
            for cv in np.arange(v0 + 8.0, v1 - 7.0, 16.0):
                lot = box(cu - 7.0, cv - 7.0, cu + 7.0, cv + 7.0)
                if piece.contains(lot) and lot.distance(kept_clear) < 12.0 and rng.random() < 0.85:
                    height = rng.uniform(8, 22) if rng.random() < 0.6 else rng.uniform(22, 45)
                    buildings.append([cu, cv, 7.0, 7.0, height, int(rng.integers(6))])

    # Zebra crossings on the arms of some intersections.
    crossings = []
    for i in range(nu):
        for j in range(nv):
            if rng.random() < 0.45:
                continue
            for du_, dv_ in ((1, 0), (-1, 0), (0, 1), (0, -1)):
                ni, nj = i + du_, j + dv_
                if not (0 <= ni < nu and 0 <= nj < nv):
                    continue
                if du_:  # arm along u: the street is horizontal (v = V[j]), width HV[j]; crossing spans v
                    d0 = HU[i] + 2.0
                    a0, a1 = U[i] + du_ * d0, U[i] + du_ * (d0 + 4.0)
                    rect = box(min(a0, a1), V[j] - HV[j], max(a0, a1), V[j] + HV[j])
                    mid = (a0 + a1) / 2
                    path = ((mid, V[j] - HV[j] - walk_w / 2), (mid, V[j] + HV[j] + walk_w / 2))
                else:
                    d0 = HV[j] + 2.0
                    b0, b1 = V[j] + dv_ * d0, V[j] + dv_ * (d0 + 4.0)
                    rect = box(U[i] - HU[i], min(b0, b1), U[i] + HU[i], max(b0, b1))
                    mid = (b0 + b1) / 2
                    path = ((U[i] - HU[i] - walk_w / 2, mid), (U[i] + HU[i] + walk_w / 2, mid))
                crossings.append(orient(rect))
                town.crossings.append(path)

    # Road segments (intersections and the street pieces between them) and lanes (one per side).
    road_segments, intersections, lanes = [], [], []
    for i in range(nu):
        for j in range(nv):
            intersections.append(box(U[i] - HU[i], V[j] - HV[j], U[i] + HU[i], V[j] + HV[j]))
    for i in range(nu):
        for j in range(nv - 1):
            seg = box(U[i] - HU[i], V[j] + HV[j], U[i] + HU[i], V[j + 1] - HV[j + 1])
            road_segments.append(seg)
            lanes += [box(U[i] - HU[i], seg.bounds[1], U[i], seg.bounds[3]),
                      box(U[i], seg.bounds[1], U[i] + HU[i], seg.bounds[3])]
    for j in range(nv):
        for i in range(nu - 1):
            seg = box(U[i] + HU[i], V[j] - HV[j], U[i + 1] - HU[i + 1], V[j] + HV[j])
            road_segments.append(seg)
            lanes += [box(seg.bounds[0], V[j] - HV[j], seg.bounds[2], V[j]),
                      box(seg.bounds[0], V[j], seg.bounds[2], V[j] + HV[j])]

    # Dividers on every street piece: the road divider on the centre line (between the two
    # directions), a lane divider on each side between the driving lane and the parking lane.
    road_dividers, lane_dividers = [], []

    def along(a, b):
        return np.linspace(a, b, int(np.ceil((b - a) / DIVIDER_NODE_STEP)) + 1)

    k = 0
    for i in range(nu):
        for j in range(nv - 1):
            t = along(V[j] + HV[j], V[j + 1] - HV[j + 1])
            road_dividers.append((k, np.column_stack([np.full_like(t, U[i]), t])))
            for side in (-1, 1):
                lane_dividers.append((k, np.column_stack([np.full_like(t, U[i] + side * LANE_DIVIDER_OFFSET), t])))
            k += 1
    for j in range(nv):
        for i in range(nu - 1):
            t = along(U[i] + HU[i], U[i + 1] - HU[i + 1])
            road_dividers.append((k, np.column_stack([t, np.full_like(t, V[j])])))
            for side in (-1, 1):
                lane_dividers.append((k, np.column_stack([t, np.full_like(t, V[j] + side * LANE_DIVIDER_OFFSET)])))
            k += 1

    # Kerb-side parking slots along every street piece, both sides, away from intersections.
    slots = []
    street_id = 0
    for i in range(nu):
        for j in range(nv - 1):  # vertical street pieces: heading along +v
            a, b = V[j] + HV[j] + 8.0, V[j + 1] - HV[j + 1] - 8.0
            for side in (1, -1):
                for t in np.arange(a, b, 6.5):  # heading +v: the left normal is -u, so lateral = -side
                    slots.append([U[i] + side * (HU[i] - 1.25), t + 3.25, np.pi / 2, street_id, -side])
            street_id += 1
    for j in range(nv):
        for i in range(nu - 1):
            a, b = U[i] + HU[i] + 8.0, U[i + 1] - HU[i + 1] - 8.0
            for side in (1, -1):
                for t in np.arange(a, b, 6.5):  # heading +u: the left normal is +v
                    slots.append([t + 3.25, V[j] + side * (HV[j] - 1.25), 0.0, street_id, side])
            street_id += 1
    slots = np.asarray(slots, dtype=np.float64)

    # Car park bays: rows across the car-park rectangle.
    cp_slots = []
    for cp in carparks:
        u0, v0, u1, v1 = cp.bounds
        for row_v in np.arange(v0 + 4.0, v1 - 3.0, 7.5):
            for col_u in np.arange(u0 + 2.5, u1 - 2.0, 2.9):
                cp_slots.append([col_u, row_v, np.pi / 2])
    cp_slots = np.asarray(cp_slots, dtype=np.float64).reshape(-1, 3)

    # Street poles along the outer edge of the walkways, every ~28 m.
    poles = []
    for blk in blocks:
        ring = LineString(blk.buffer(-0.35, join_style="mitre").exterior.coords)
        for d in np.arange(5.0, ring.length, 28.0):
            p = ring.interpolate(d)
            poles.append([p.x, p.y])
    poles = np.asarray(poles, dtype=np.float64).reshape(-1, 2)

    # Everything to global coordinates.
    g = town.geom_to_global
    town.layers = {
        "drivable_area": [orient(g(p)) for p in drivable_polys],
        "walkway": [orient(g(p)) for p in walkways],
        "ped_crossing": [orient(g(p)) for p in crossings],
        "carpark_area": [orient(g(p)) for p in carparks],
        "road_segment": [orient(g(p)) for p in road_segments + intersections],
        "lane": [orient(g(p)) for p in lanes],
    }
    town.lines = {"road_divider": [(k, town.to_global(xy)) for k, xy in road_dividers],
                  "lane_divider": [(k, town.to_global(xy)) for k, xy in lane_dividers]}
    town.intersection_count = len(intersections)
    town.plazas = [g(p) for p in plazas]
    bl = np.asarray(buildings, dtype=np.float64).reshape(-1, 6)
    town.buildings = np.column_stack([town.to_global(bl[:, :2]), bl[:, 2:5], np.full(len(bl), angle), bl[:, 5]])
    town.poles = town.to_global(poles) if len(poles) else poles
    if len(slots):
        slots = np.column_stack([town.to_global(slots[:, :2]), slots[:, 2] + angle, slots[:, 3:5]])
    town.kerb_slots = slots
    if len(cp_slots):
        cp_slots = np.column_stack([town.to_global(cp_slots[:, :2]), cp_slots[:, 2] + angle])
    town.carpark_slots = cp_slots
    town.walk_rings = [town.to_global(r) for r in town.walk_rings]
    town.crossings = [(town.to_global(np.array(a)), town.to_global(np.array(b))) for a, b in town.crossings]
    town.walk_width = walk_w
    _rasterise(town)
    return town


def _fill(raster, origin, poly: Polygon, value: int) -> None:
    """Fill one polygon (holes kept) into the raster, working in its bounding window only."""
    x0, y0, x1, y1 = poly.bounds
    c0 = max(int(np.floor((x0 - origin[0]) / RASTER_RES)) - 1, 0)
    r0 = max(int(np.floor((y0 - origin[1]) / RASTER_RES)) - 1, 0)
    c1 = min(int(np.ceil((x1 - origin[0]) / RASTER_RES)) + 2, raster.shape[1])
    r1 = min(int(np.ceil((y1 - origin[1]) / RASTER_RES)) + 2, raster.shape[0])
    if c1 <= c0 or r1 <= r0:
        return
    shift = 4  # sub-pixel precision for cv2.fillPoly
    scale = (1 << shift) / RASTER_RES
    rings = [poly.exterior] + list(poly.interiors)
    pts = [
        np.round((np.asarray(r.coords)[:, :2] - origin - [c0 * RASTER_RES, r0 * RASTER_RES]) * scale
                 - (1 << (shift - 1)))
        .astype(np.int32)
        for r in rings
    ]
    tmp = np.zeros((r1 - r0, c1 - c0), dtype=np.uint8)
    cv2.fillPoly(tmp, pts, 1, lineType=cv2.LINE_8, shift=shift)
    raster[r0:r1, c0:c1][tmp == 1] = value


def _rasterise(town: Town) -> None:
    """Ground labels at RASTER_RES m/px over the town plus a margin (cv2.fillPoly, layer order)."""
    allgeom = shapely.unary_union(town.layers["drivable_area"] + town.layers["walkway"])
    x0, y0, x1, y1 = allgeom.bounds
    margin = 60.0
    origin = np.array([np.floor(x0 - margin), np.floor(y0 - margin)])
    w = int(np.ceil((x1 + margin - origin[0]) / RASTER_RES))
    h = int(np.ceil((y1 + margin - origin[1]) / RASTER_RES))
    raster = np.zeros((h, w), dtype=np.uint8)
    for p in town.plazas:
        _fill(raster, origin, p, PLAZA)
    for p in town.layers["drivable_area"]:
        _fill(raster, origin, p, DRIVABLE)
    for p in town.layers["walkway"]:
        _fill(raster, origin, p, WALKWAY)
    for p in town.layers["carpark_area"]:
        _fill(raster, origin, p, CARPARK)
    # Lane markings: dashed centre lines on the street pieces, bay lines in the car park.
    marks = []
    U, V, HU, HV = town.U, town.V, town.HU, town.HV
    for u in U:
        for j in range(len(V) - 1):
            for t in np.arange(V[j] + HV[j] + 2.0, V[j + 1] - HV[j + 1] - 2.0, 9.0):
                marks.append(box(u - 0.08, t, u + 0.08, min(t + 3.0, V[j + 1] - HV[j + 1] - 2.0)))
    for v in V:
        for i in range(len(U) - 1):
            for t in np.arange(U[i] + HU[i] + 2.0, U[i + 1] - HU[i + 1] - 2.0, 9.0):
                marks.append(box(t, v - 0.08, min(t + 3.0, U[i + 1] - HU[i + 1] - 2.0), v + 0.08))
    for p in marks:
        _fill(raster, origin, town.geom_to_global(p), MARKING)
    for x, y, yaw in town.carpark_slots:
        c, s = np.cos(yaw), np.sin(yaw)
        # a bay line on the right of each bay, along the bay's length
        cx, cy = x + s * 1.45, y - c * 1.45
        line = affinity.rotate(box(-2.4, -0.06, 2.4, 0.06), yaw, origin=(0, 0), use_radians=True)
        _fill(raster, origin, affinity.translate(line, cx, cy), MARKING)
    # Zebra stripes: only the painted bars carry the crossing label (the map polygon is the whole crossing).
    for poly in town.layers["ped_crossing"]:
        _fill_zebra(raster, origin, poly)
    town.raster = raster
    town.raster_origin = origin


def _fill_zebra(raster, origin, poly: Polygon) -> None:
    """Paint zebra bars (0.5 m on, 0.5 m off across the road) inside a crossing rectangle."""
    rect = poly.minimum_rotated_rectangle
    pts = np.asarray(rect.exterior.coords)[:4]
    # The two edges that leave corner 0 span the rectangle from there, whichever is longer.
    e1, e2 = pts[1] - pts[0], pts[3] - pts[0]
    # the long side spans the road; bars run along the short side
    along, across = (e1, e2) if np.linalg.norm(e1) > np.linalg.norm(e2) else (e2, e1)
    start = pts[0]
    length = np.linalg.norm(along)
    unit = along / length
    for d in np.arange(0.25, length - 0.75 + 1e-9, 1.0):  # every bar ends 0.25 m or more inside
        a = start + unit * d
        bar = Polygon([a, a + unit * 0.5, a + unit * 0.5 + across, a + across])
        _fill(raster, origin, bar, CROSSING)


# -- the map expansion (nuScenes v1.3 schema) ---------------------------------------------------
MAP_KEYS = (
    "version", "canvas_edge", "node", "line", "polygon", "drivable_area", "road_segment", "road_block",
    "lane", "ped_crossing", "walkway", "stop_line", "carpark_area", "road_divider", "lane_divider",
    "traffic_light", "arcline_path_3", "connectivity", "lane_connector",
)


def map_expansion(town: Town, token) -> dict:
    """The town as a nuScenes map-expansion dict (all 19 top-level keys, version '1.3').

    ``token(kind, key)`` returns a deterministic 32-hex token. Coordinates are rounded to 1 mm.
    """
    nodes, polygons = [], []

    def add_ring(coords, tag):
        toks = []
        for k, (x, y) in enumerate(np.asarray(coords)[:-1, :2]):
            t = token("node", f"{tag}:{k}")
            nodes.append({"token": t, "x": round(float(x), 3), "y": round(float(y), 3)})
            toks.append(t)
        return toks

    def add_polygon(poly: Polygon, tag: str) -> str:
        ptok = token("polygon", tag)
        ext = add_ring(poly.exterior.coords, f"{tag}:ext")
        holes = [{"node_tokens": add_ring(r.coords, f"{tag}:hole{h}")} for h, r in enumerate(poly.interiors)]
        polygons.append({"token": ptok, "exterior_node_tokens": ext, "holes": holes})
        return ptok

    loc = town.location
    out = {k: [] for k in MAP_KEYS}
    out["version"] = "1.3"
    out["canvas_edge"] = list(CANVAS_EDGE[loc])
    out["arcline_path_3"] = {}
    out["connectivity"] = {}
    out["drivable_area"] = [
        {"token": token("drivable_area", f"{loc}:0"),
         "polygon_tokens": [add_polygon(p, f"{loc}:drivable:{k}") for k, p in enumerate(town.layers["drivable_area"])]}
    ]
    da_tok = out["drivable_area"][0]["token"]
    seg_toks = []
    for k, p in enumerate(town.layers["road_segment"]):
        t = token("road_segment", f"{loc}:{k}")
        seg_toks.append(t)
        out["road_segment"].append({
            "token": t, "polygon_token": add_polygon(p, f"{loc}:road_segment:{k}"),
            "is_intersection": k >= len(town.layers["road_segment"]) - town.intersection_count,
            "drivable_area_token": da_tok,
        })
    for k, p in enumerate(town.layers["lane"]):
        out["lane"].append({
            "token": token("lane", f"{loc}:{k}"), "polygon_token": add_polygon(p, f"{loc}:lane:{k}"),
            "lane_type": "CAR", "from_edge_line_token": "", "to_edge_line_token": "",
            "left_lane_divider_segments": [], "right_lane_divider_segments": [],
        })
    for k, p in enumerate(town.layers["ped_crossing"]):
        out["ped_crossing"].append({
            "token": token("ped_crossing", f"{loc}:{k}"),
            "polygon_token": add_polygon(p, f"{loc}:ped_crossing:{k}"), "road_segment_token": "",
        })
    for k, p in enumerate(town.layers["walkway"]):
        out["walkway"].append({"token": token("walkway", f"{loc}:{k}"),
                               "polygon_token": add_polygon(p, f"{loc}:walkway:{k}")})
    for k, p in enumerate(town.layers["carpark_area"]):
        out["carpark_area"].append({
            "token": token("carpark_area", f"{loc}:{k}"), "polygon_token": add_polygon(p, f"{loc}:carpark:{k}"),
            "orientation": round(float(town.angle + np.pi / 2), 6), "road_block_token": "",
        })
    for layer, lines in town.lines.items():
        for k, (segment, xy) in enumerate(lines):
            tag = f"{loc}:{layer}:{k}"
            closed = np.concatenate([xy, xy[:1]])  # add_ring drops the last point
            node_tokens = add_ring(closed, tag)
            line_token = token("line", tag)
            out["line"].append({"token": line_token, "node_tokens": node_tokens})
            rec = {"token": token(layer, f"{loc}:{k}"), "line_token": line_token}
            if layer == "road_divider":
                rec["road_segment_token"] = seg_toks[segment]
            else:
                rec["lane_divider_segments"] = [{"node_token": t, "segment_type": "SINGLE_DASHED_WHITE"}
                                                for t in node_tokens]
            out[layer].append(rec)
    out["node"] = nodes
    out["polygon"] = polygons
    return out
