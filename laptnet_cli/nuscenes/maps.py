"""The nuScenes map expansion (``maps/expansion/<location>.json``): polygon layers as shapely
geometries with holes, line layers as LineStrings, and a spatial index per layer.

Why: the devkit intersects every record of a layer with the patch for every query (no spatial
index); a 100 m patch here touches only the polygons whose bounding boxes meet it (STRtree).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import shapely

from laptnet_cli.conventions import MAP_LINE_LAYERS, MAP_POLYGON_LAYERS
from laptnet_cli.errors import LaptnetError
from laptnet_cli.nuscenes.jsonfile import read_json


def _polygons_of(geometry) -> list:
    """The polygons inside a geometry returned by ``make_valid`` (lines and points dropped)."""
    if isinstance(geometry, shapely.Polygon):
        return [] if geometry.is_empty else [geometry]
    if hasattr(geometry, "geoms"):
        return [p for g in geometry.geoms for p in _polygons_of(g)]
    return []


def _checked_version(path: Path, version) -> str:
    """The map expansion's ``version`` (a missing key is 1.0, as the devkit reads it); older than 1.3
    (before the ``lane`` and divider layers of the current schema) is refused in one line."""
    try:
        number = tuple(int(p) for p in str(version).split("."))
    except ValueError:
        raise LaptnetError(f"{path}: unreadable map expansion version {version!r}; download the nuScenes map "
                           "expansion v1.3 (nuscenes.org/download)") from None
    if number < (1, 3):
        raise LaptnetError(f"{path}: map expansion version {version} is older than 1.3 (another schema, no 'lane' "
                           "layer); download the nuScenes map expansion v1.3 (nuscenes.org/download) into "
                           "DATAROOT/maps/expansion/")
    return str(version)


class MapExpansion:
    """Polygon layers of one location, in global metres, each with an STRtree."""

    def __init__(self, path):
        self.path = Path(path)
        self.location = self.path.stem
        data = read_json(self.path, dict, missing="map expansion file missing")
        self.version = _checked_version(self.path, data.get("version", "1.0"))
        for key in ("node", "polygon"):
            if not isinstance(data.get(key), list):
                raise LaptnetError(f"{self.path}: missing or invalid top-level key '{key}'")
        self.canvas_edge = data.get("canvas_edge")
        try:
            node_index = {n["token"]: i for i, n in enumerate(data["node"])}
            node_xy = np.array([(n["x"], n["y"]) for n in data["node"]], dtype=np.float64).reshape(-1, 2)
        except (KeyError, TypeError, ValueError):
            raise LaptnetError(f"{self.path}: every node needs 'token', 'x' and 'y'") from None
        finite = np.isfinite(node_xy).all(axis=1)
        if not finite.all():  # shapely (GEOS) cannot build or test geometries with NaN or infinite corners
            bad = int(np.flatnonzero(~finite)[0])
            raise LaptnetError(f"{self.path}: node {data['node'][bad]['token']} has a non-finite coordinate "
                               f"(x={data['node'][bad]['x']!r}, y={data['node'][bad]['y']!r})")
        self._polygon_records = {}
        for rec in data["polygon"]:
            if not isinstance(rec, dict) or "token" not in rec or "exterior_node_tokens" not in rec:
                raise LaptnetError(f"{self.path}: a polygon record lacks 'token' or 'exterior_node_tokens'")
            self._polygon_records[rec["token"]] = rec
        self._node_index, self._node_xy = node_index, node_xy
        self._cache: dict = {}
        self.repaired: dict[str, int] = {}
        self._layer_records = {name: data[name] for name in MAP_POLYGON_LAYERS + MAP_LINE_LAYERS
                               if isinstance(data.get(name), list)}
        self.layer_names = [name for name, recs in self._layer_records.items() if recs]
        self._line_records = data.get("line") if isinstance(data.get("line"), list) else None

    def has_layer(self, layer: str) -> bool:
        """Whether the file has the layer's key (a list; it may be empty)."""
        return layer in self._layer_records

    def record_count(self, layer: str) -> int:
        """The number of records of a layer (LaptnetError if the map lacks it)."""
        self._require(layer)
        return len(self._layer_records[layer])

    def _require(self, layer: str) -> None:
        if layer not in self._layer_records:
            kind = "line" if layer in MAP_LINE_LAYERS else "polygon"
            raise LaptnetError(f"{self.path}: map has no {kind} layer '{layer}'")

    def lines(self, layer: str) -> tuple:
        """``(lines, tree)``: a line layer's LineStrings (global metres) in record order, each record's
        ``line_token`` resolved to its ``line``'s ``node_tokens``; records whose line has no node are
        skipped (as the devkit skips them); an STRtree over them."""
        key = ("lines", layer)
        if key in self._cache:
            return self._cache[key]
        self._require(layer)
        if self._line_records is None:
            raise LaptnetError(f"{self.path}: missing or invalid top-level key 'line' (needed by layer '{layer}')")
        if "_line_index" not in self.__dict__:
            try:
                self._line_index = {rec["token"]: rec for rec in self._line_records}
            except (KeyError, TypeError):
                raise LaptnetError(f"{self.path}: a line record lacks 'token'") from None
        out = []
        for rec in self._layer_records[layer]:
            rec = rec if isinstance(rec, dict) else {}
            token = rec.get("line_token")
            line = self._line_index.get(token)
            if line is None or not isinstance(line.get("node_tokens"), list):
                raise LaptnetError(f"{self.path}: {layer} record {rec.get('token', '?')} names no line with "
                                   f"'node_tokens' (line_token {token!r})")
            nodes = line["node_tokens"]
            if len(nodes) == 1:
                raise LaptnetError(f"{self.path}: line {token} has a single node (a line needs 0 or >= 2)")
            if nodes:
                out.append(shapely.LineString(self._coords(nodes, token)))
        lines = np.empty(len(out), dtype=object)
        lines[:] = out
        self._cache[key] = (lines, shapely.STRtree(lines))
        return self._cache[key]

    def _coords(self, tokens, polygon_token: str) -> np.ndarray:
        try:
            return self._node_xy[[self._node_index[t] for t in tokens]]
        except KeyError as exc:
            raise LaptnetError(f"{self.path}: polygon {polygon_token} references unknown node {exc.args[0]}") from None

    def _build_polygon(self, token: str) -> shapely.Polygon:
        rec = self._polygon_records.get(token)
        if rec is None:
            raise LaptnetError(f"{self.path}: layer record references unknown polygon {token}")
        exterior = self._coords(rec["exterior_node_tokens"], token)
        holes = rec.get("holes", []) or []
        if not all(isinstance(h, dict) and "node_tokens" in h for h in holes):
            raise LaptnetError(f"{self.path}: polygon {token} has a hole without 'node_tokens'")
        holes = [self._coords(h["node_tokens"], token) for h in holes]
        if len(exterior) < 3:
            raise LaptnetError(f"{self.path}: polygon {token} has fewer than 3 exterior nodes")
        return shapely.Polygon(exterior, [h for h in holes if len(h) >= 3])

    def _layer(self, layer: str) -> tuple:
        if layer in self._cache:
            return self._cache[layer]
        self._require(layer)
        polygons, repaired = [], 0
        for rec in self._layer_records[layer]:
            tokens = rec.get("polygon_tokens") if layer == "drivable_area" else [rec.get("polygon_token")]
            if not tokens or any(t is None for t in tokens):
                raise LaptnetError(f"{self.path}: {layer} record {rec.get('token', '?')} has no polygon token")
            for token in tokens:
                poly = self._build_polygon(token)
                if not poly.is_valid:
                    repaired += 1
                    polygons.extend(_polygons_of(shapely.make_valid(poly)))
                else:
                    polygons.append(poly)
        tree = shapely.STRtree(polygons)
        self.repaired[layer] = repaired
        self._cache[layer] = (polygons, tree)
        return self._cache[layer]

    def polygons(self, layer: str) -> list:
        """Every polygon of a layer (drivable_area records expand to all their polygons)."""
        return list(self._layer(layer)[0])

    def as_defined(self, layer: str) -> tuple:
        """``(polygons, valid, tree)``: a layer's polygons as the map defines them (none repaired), in
        record order (drivable_area: each record's ``polygon_tokens`` in turn), their ``is_valid`` and
        an STRtree over them. The field rule needs them so: the devkit's ``get_map_mask`` paints them
        in this order (a later hole clears earlier fills) and skips the invalid ones of every layer
        but drivable_area."""
        key = ("as_defined", layer)
        if key not in self._cache:
            self._require(layer)
            tokens = [t for rec in self._layer_records[layer]
                      for t in (rec.get("polygon_tokens") if layer == "drivable_area" else [rec.get("polygon_token")])
                      or [None]]
            if any(t is None for t in tokens):
                raise LaptnetError(f"{self.path}: a {layer} record has no polygon token")
            polygons = np.array([self._build_polygon(t) for t in tokens], dtype=object)
            self._cache[key] = (polygons, shapely.is_valid(polygons), shapely.STRtree(polygons))
        return self._cache[key]

    def flat_lines(self, layer: str) -> tuple:
        """``(lines, coords (V, 2), offsets (L + 1,), tree)``: :meth:`lines` with their coordinates
        as one flat array, line k's being ``coords[offsets[k]:offsets[k + 1]]``."""
        key = ("flat_lines", layer)
        if key not in self._cache:
            lines, tree = self.lines(layer)
            coords, index = shapely.get_coordinates(lines, return_index=True)
            self._cache[key] = (lines, coords, np.searchsorted(index, np.arange(len(lines) + 1)), tree)
        return self._cache[key]

    def query(self, layer: str, geometry) -> list:
        """The polygons of ``layer`` that intersect ``geometry`` (global metres), via the STRtree."""
        return self.query_many(layer, [geometry])[0]

    def query_many(self, layer: str, geometries) -> list:
        """:meth:`query` of each geometry, in one STRtree call: per geometry its polygons, in layer order."""
        polygons = self._layer(layer)[0]
        which, index = self.query_index_many(layer, geometries)
        bounds = np.searchsorted(which, np.arange(len(geometries) + 1))
        return [[polygons[i] for i in index[bounds[k]:bounds[k + 1]]] for k in range(len(geometries))]

    def query_index_many(self, layer: str, geometries) -> tuple:
        """``(which, index)``: each (geometry, polygon) pair that intersects, as the geometry's position
        and the polygon's index in :meth:`polygons`, ordered by geometry, then layer order."""
        tree = self._layer(layer)[1]
        which, index = tree.query(np.asarray(geometries, dtype=object).reshape(-1), predicate="intersects")
        order = np.lexsort((index, which))
        return which[order], index[order]

    def flat(self, layer: str) -> tuple:
        """A layer's polygons (:meth:`polygons`, an object array) and their coordinates as flat arrays,
        read once: ``(polygons, coords (V, 2), ring_start (V,) bool, offsets (P + 1,))``, polygon k's
        rings (shell, then holes, each closed) being ``coords[offsets[k]:offsets[k + 1]]`` in shapely's
        order, ``ring_start`` True at each ring's first vertex. Lets gen-gt move the coordinates of a
        sample's polygons to its grid frame without a shapely geometry per sample."""
        key = ("flat", layer)
        if key not in self._cache:
            polygons = np.empty(len(self._layer(layer)[0]), dtype=object)
            polygons[:] = self._layer(layer)[0]
            rings, ring_polygon = shapely.get_rings(polygons, return_index=True)
            coords, coord_ring = shapely.get_coordinates(rings, return_index=True)
            offsets = np.searchsorted(ring_polygon[coord_ring], np.arange(len(polygons) + 1))
            ring_start = np.concatenate([[True], coord_ring[1:] != coord_ring[:-1]])[:len(coords)]
            self._cache[key] = (polygons, coords, ring_start, offsets)
        return self._cache[key]

    @property
    def bounds(self) -> tuple:
        """(xmin, ymin, xmax, ymax) of all nodes."""
        if len(self._node_xy) == 0:
            return (0.0, 0.0, 0.0, 0.0)
        lo, hi = self._node_xy.min(axis=0), self._node_xy.max(axis=0)
        return (float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1]))
