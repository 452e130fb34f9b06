"""The on-disk depth-map format (spec §4): what precompute-depth writes and :class:`DepthMaps` reads.

One folder: ``manifest.json`` plus Parquet shards, one row per (sample, camera) in GT sample
order and CAMERA_CHANNELS order: ``sample_token``, ``camera``, ``n_points``, and per factor d
``depth_<d>``: the float16 (fH/d, fW/d) map, row-major, little-endian ``binary``::

    depth = DepthMaps.open("out/depth", preprocessing=prep)   # refuses another preprocessing
    for token, s in depth:                                    # DepthSample(token, maps, n_points)
        s.maps[16]                                            # (6, fH/16, fW/16) float32
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from laptnet_cli.conventions import CAMERA_CHANNELS
from laptnet_cli.errors import LaptnetError
from laptnet_cli.outputs import DEPTH_KIND
from laptnet_cli.preprocessing import ImagePreprocessing, check_factors
from laptnet_cli.shards import (
    ShardedReader,
    fixed_binary_column,
    fixed_binary_values,
    int64_column,
    read_manifest,
    read_parquet_columns,
    stage_header,
    string_column,
    verify_shards,
)

FORMAT = DEPTH_KIND
DTYPE = "float16-le"


def manifest_header(dataset, preprocessing, factors, lidar, splits) -> dict:
    """The manifest's fixed keys (spec §4); also what decides whether a folder can be resumed."""
    return {
        **stage_header(FORMAT, dataset, splits),
        "preprocessing": preprocessing.to_dict(),
        "downsample": list(factors),
        "lidar": lidar.to_dict(),
        "cameras": list(CAMERA_CHANNELS),
        "dtype": DTYPE,
        "columns": ["sample_token", "camera", "n_points"] + [f"depth_{d}" for d in factors],
    }


def shard_table(tokens, maps_per_sample, n_points_per_sample, factors, cameras):
    """The Parquet table of one shard: one row per (sample, camera), cameras in ``cameras`` order."""
    import pyarrow as pa

    n_cams = len(cameras)
    columns = {
        "sample_token": string_column(token for token in tokens for _ in range(n_cams)),
        "camera": string_column(list(cameras) * len(tokens)),
        "n_points": int64_column(np.concatenate(n_points_per_sample) if tokens else np.zeros(0, np.int64)),
    }
    for d in factors:
        if tokens:
            stacked = np.concatenate([m[d] for m in maps_per_sample])
        else:
            stacked = np.zeros((0, 1, 1), np.float16)
        columns[f"depth_{d}"] = fixed_binary_column(np.ascontiguousarray(stacked, dtype="<f2"))
    return pa.table(columns)


@dataclass(frozen=True)
class DepthSample:
    """The depth maps of one sample: ``maps[d]`` is (cameras, fH/d, fW/d), cameras in manifest order."""

    token: str
    maps: dict
    n_points: np.ndarray


class DepthMaps(ShardedReader):
    """Reader of a ``precompute-depth`` folder, checked against the caller's preprocessing.

    ``DepthMaps.open(out, preprocessing=prep)`` refuses (LaptnetError) a folder whose recorded
    preprocessing differs from ``prep``; iterate for ``(token, DepthSample)`` in GT order, shard by
    shard (one shard in memory at a time), or ``get(token)`` for one sample (the vocabulary of
    :class:`~laptnet_cli.shards.ShardedReader`).
    """

    FORMATS = (FORMAT,)
    WHAT = "depth maps"

    def __init__(self, out, manifest: dict, factors=None, dtype=np.float32):
        super().__init__(out, manifest)
        self.preprocessing = _recorded_preprocessing(self.out, manifest)
        self.cameras = tuple(manifest["cameras"])
        self.rows_per_sample = len(self.cameras)
        self.factors = tuple(int(d) for d in manifest["downsample"]) if factors is None else tuple(factors)
        self.dtype = np.dtype(dtype)

    @classmethod
    def open(cls, out, preprocessing=None, factors=None, dtype=np.float32, verify: bool = True,
             expected_format: str | None = None) -> DepthMaps:
        """Open a finished folder: read the manifest, compare its preprocessing with ``preprocessing``
        (when given) and (by default) check every shard's sha256. ``factors`` None: all recorded."""
        manifest = read_manifest(out, cls.format_name(expected_format))
        where = Path(out) / "manifest.json"
        for key in ("preprocessing", "downsample", "cameras", "dtype"):
            if key not in manifest:
                raise LaptnetError(f"{where}: missing key '{key}'")
        if manifest["dtype"] != DTYPE:
            raise LaptnetError(f"{where}: key 'dtype': '{manifest['dtype']}' is not supported (this tool reads "
                               f"{DTYPE})")
        cameras = manifest["cameras"]
        if not isinstance(cameras, list) or not cameras or not all(isinstance(c, str) and c for c in cameras):
            raise LaptnetError(f"{where}: key 'cameras' must be a non-empty list of channel names, got {cameras!r}")
        recorded = _recorded_preprocessing(out, manifest)
        if not isinstance(manifest["downsample"], list):
            raise LaptnetError(f"{where}: key 'downsample' must be a list of factors, got {manifest['downsample']!r}")
        have = list(check_factors(recorded.final_dim, manifest["downsample"], f"{where}: key 'downsample'"))
        if preprocessing is not None:
            preprocessing.ensure_same(recorded, str(where))
        if factors is None:
            factors = have
        else:
            factors = [int(d) for d in factors]
            missing = [d for d in factors if d not in have]
            if missing:
                raise LaptnetError(
                    f"{where}: no depth maps for --downsample {', '.join(map(str, missing))} "
                    f"(recorded: {', '.join(map(str, have))})"
                )
        if verify:
            verify_shards(out, manifest)
        return cls(out, manifest, factors, dtype)

    def shape(self, factor: int) -> tuple[int, int, int]:
        f_h, f_w = self.preprocessing.final_dim
        return (len(self.cameras), f_h // factor, f_w // factor)

    def _shard_tokens(self, k: int) -> list:
        return read_parquet_columns(self._path(k), ["sample_token"]).column("sample_token").to_pylist()[
            :: len(self.cameras)]

    def _load(self, k: int) -> tuple:
        path = self._path(k)
        columns = ["sample_token", "camera", "n_points"] + [f"depth_{d}" for d in self.factors]
        table = read_parquet_columns(path, columns)
        n_cams = len(self.cameras)
        tokens = table.column("sample_token").to_pylist()[::n_cams]
        cams = table.column("camera").to_pylist()
        if cams != list(self.cameras) * len(tokens):
            raise LaptnetError(f"{path}: rows are not grouped by sample in the camera order {', '.join(self.cameras)}")
        counts = table.column("n_points").to_numpy().reshape(-1, n_cams)
        maps = {
            d: _decode(table.column(f"depth_{d}"), self.shape(d), path, d)
            .astype(self.dtype)
            .reshape((-1,) + self.shape(d))
            for d in self.factors
        }
        return tokens, [DepthSample(tok, {d: maps[d][i] for d in self.factors}, counts[i]) for i, tok in
                        enumerate(tokens)]

    def _row(self, samples: list, r: int) -> DepthSample:
        return samples[r]


def _recorded_preprocessing(out, manifest):
    return ImagePreprocessing.from_dict(manifest.get("preprocessing"), str(Path(out) / "manifest.json"))


def _decode(column, shape, path, factor) -> np.ndarray:
    """(rows, Hd, Wd) float16 from a binary (or fixed-size list) column, without a row loop."""
    import pyarrow as pa

    n = len(column)
    cells = shape[1] * shape[2]
    arr = column.combine_chunks() if isinstance(column, pa.ChunkedArray) else column
    if pa.types.is_binary(arr.type) or pa.types.is_large_binary(arr.type):
        data = fixed_binary_values(arr, 2 * cells, path, f"depth_{factor}")  # float16 maps of Hd x Wd
        return data.view("<f2").reshape(n, shape[1], shape[2])
    if pa.types.is_fixed_size_list(arr.type) and arr.type.list_size == cells:
        return arr.flatten().to_numpy(zero_copy_only=False).astype("<f2").reshape(n, shape[1], shape[2])
    raise LaptnetError(f"{path}: column depth_{factor} has type {arr.type}, expected binary float16 maps")
