"""Map expansion reader: polygons with holes, repair of invalid ones, and the STRtree query
against a brute-force scan on random cases."""

import json

import numpy as np
import pytest
import shapely
from shapely.geometry import Polygon, box

from laptnet_cli.errors import LaptnetError
from laptnet_cli.nuscenes import MapExpansion


class MapBuilder:
    """Writes map-expansion JSON from shapely polygons (nodes + polygon records + layers)."""

    def __init__(self):
        self.nodes, self.polygons, self.layers = [], [], {}

    def _ring(self, coords):
        tokens = []
        for x, y in coords:
            tok = f"n{len(self.nodes)}"
            self.nodes.append({"token": tok, "x": float(x), "y": float(y)})
            tokens.append(tok)
        return tokens

    def add(self, layer, polys):
        tokens = []
        for poly in polys:
            tok = f"p{len(self.polygons)}"
            self.polygons.append({
                "token": tok,
                "exterior_node_tokens": self._ring(list(poly.exterior.coords)[:-1]),
                "holes": [{"node_tokens": self._ring(list(h.coords)[:-1])} for h in poly.interiors],
            })
            tokens.append(tok)
        if layer == "drivable_area":
            records = self.layers.setdefault(layer, [])
            records.append({"token": f"d{len(records)}", "polygon_tokens": tokens})
        else:
            records = self.layers.setdefault(layer, [])
            records.extend({"token": f"{layer}{i}", "polygon_token": t} for i, t in enumerate(tokens))

    def write(self, path):
        data = {"version": "1.3", "node": self.nodes, "polygon": self.polygons, "line": []}
        data.update(self.layers)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(data))
        return path


def test_polygons_keep_holes_and_drivable_area_expands(tmp_path):
    ring = Polygon([(0, 0), (40, 0), (40, 40), (0, 40)], [[(10, 10), (30, 10), (30, 30), (10, 30)]])
    b = MapBuilder()
    b.add("drivable_area", [ring, box(100, 0, 110, 10)])
    b.add("walkway", [box(-5, 0, 0, 40)])
    m = MapExpansion(b.write(tmp_path / "maps/expansion/boston-seaport.json"))
    assert m.location == "boston-seaport"
    assert set(m.layer_names) == {"drivable_area", "walkway"}
    da = m.polygons("drivable_area")
    assert len(da) == 2 and da[0].equals(ring) and len(da[0].interiors) == 1
    assert m.bounds == (-5.0, 0.0, 110.0, 40.0)
    # a patch inside the hole touches no drivable area; one on the hole's edge does
    assert m.query("drivable_area", box(12, 12, 28, 28)) == []
    assert len(m.query("drivable_area", box(12, 12, 30, 28))) == 1
    with pytest.raises(LaptnetError, match="no polygon layer 'lane'"):
        m.polygons("lane")


def test_invalid_polygon_is_repaired_and_counted(tmp_path):
    b = MapBuilder()
    bowtie = Polygon([(0, 0), (10, 10), (10, 0), (0, 10)])
    assert not bowtie.is_valid
    b.add("walkway", [bowtie, box(20, 20, 21, 21)])
    m = MapExpansion(b.write(tmp_path / "m.json"))
    polys = m.polygons("walkway")
    assert m.repaired["walkway"] == 1
    assert all(p.is_valid for p in polys)
    assert np.isclose(sum(p.area for p in polys), 50 + 1)  # two triangles of the bow-tie + the square


def random_polygon(rng, centre, scale):
    angles = np.sort(rng.uniform(0, 2 * np.pi, rng.integers(3, 9)))
    radii = rng.uniform(0.3, 1.0, len(angles)) * scale
    shell = np.c_[centre[0] + radii * np.cos(angles), centre[1] + radii * np.sin(angles)]
    poly = Polygon(shell)
    if rng.random() < 0.4:
        hole = shapely.affinity.scale(poly, 0.3, 0.3)
        poly = Polygon(shell, [list(hole.exterior.coords)])
    return poly


def test_query_equals_brute_force_scan_on_random_maps(tmp_path):
    rng = np.random.default_rng(0)
    b = MapBuilder()
    polys = [random_polygon(rng, rng.uniform(0, 2000, 2), rng.uniform(2, 60)) for _ in range(400)]
    b.add("walkway", polys)
    m = MapExpansion(b.write(tmp_path / "m.json"))
    stored = m.polygons("walkway")
    patches, expected_all = [], []
    for _ in range(60):
        c = rng.uniform(0, 2000, 2)
        patch = shapely.affinity.rotate(box(c[0] - 50, c[1] - 50, c[0] + 50, c[1] + 50), rng.uniform(0, 180),
                                        origin=tuple(c))
        expected = [p for p in stored if p.intersects(patch)]
        got = m.query("walkway", patch)
        assert [p.wkb for p in got] == [p.wkb for p in expected]
        patches.append(patch)
        expected_all.append(expected)
    # several patches in one STRtree call: each one's polygons, in layer order (an empty one too)
    patches.append(box(-900, -900, -800, -800))
    expected_all.append([])
    got_all = m.query_many("walkway", patches)
    assert [[p.wkb for p in got] for got in got_all] == [[p.wkb for p in exp] for exp in expected_all]


def test_bad_map_files(tmp_path):
    with pytest.raises(LaptnetError, match="map expansion file missing"):
        MapExpansion(tmp_path / "none.json")
    bad = tmp_path / "bad.json"
    bad.write_text("{")
    with pytest.raises(LaptnetError, match=r"bad\.json: malformed JSON"):
        MapExpansion(bad)
    bad.write_text(json.dumps({"version": "1.3", "polygon": []}))
    with pytest.raises(LaptnetError, match="top-level key 'node'"):
        MapExpansion(bad)
    bad.write_text(json.dumps({"version": "1.3", "node": [],
                               "polygon": [{"token": "p", "exterior_node_tokens": ["a", "b", "c"], "holes": []}],
                               "walkway": [{"token": "w", "polygon_token": "p"}]}))
    with pytest.raises(LaptnetError, match="polygon p references unknown node a"):
        MapExpansion(bad).polygons("walkway")


def test_hole_without_node_tokens_and_unreadable_file(tmp_path):
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"version": "1.3",
                               "node": [{"token": "a", "x": 0, "y": 0}, {"token": "b", "x": 1, "y": 0},
                                        {"token": "c", "x": 0, "y": 1}],
                               "polygon": [{"token": "p", "exterior_node_tokens": ["a", "b", "c"], "holes": [{}]}],
                               "walkway": [{"token": "w", "polygon_token": "p"}]}))
    with pytest.raises(LaptnetError, match="polygon p has a hole without 'node_tokens'"):
        MapExpansion(bad).polygons("walkway")
    bad.write_bytes(b'{"node": "\xff\xfe"}')
    with pytest.raises(LaptnetError, match="not UTF-8 JSON"):
        MapExpansion(bad)
