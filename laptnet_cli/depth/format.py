"""The on-disk depth-map format (spec §4): what precompute-depth writes and :class:`DepthMaps` reads.

One folder: ``manifest.json`` plus Parquet shards, one row per (sample, camera) in GT sample
order and CAMERA_CHANNELS order: ``sample_token``, ``camera``, ``n_points``, and per factor d
``depth_<d>``: the float16 (fH/d, fW/d) map, row-major, little-endian ``binary``::

    depth = DepthMaps.open("out/depth", preprocessing=prep)   # refuses another preprocessing
    for s in depth:                                           # DepthSample(sample_token, maps, n_points)
        s.maps[16]                                            # (6, fH/16, fW/16) float32
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from laptnet_cli.conventions import CAMERA_CHANNELS
from laptnet_cli.errors import LaptnetError
from laptnet_cli.preprocessing import ImagePreprocessing, check_factors
from laptnet_cli.shards import (
    fixed_binary_column,
    fixed_binary_values,
    int64_column,
    read_manifest,
    read_parquet_columns,
    stage_header,
    string_column,
    verify_shards,
)

FORMAT = "laptnet-depth"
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

    sample_token: str
    maps: dict
    n_points: np.ndarray


class DepthMaps:
    """Reader of a ``precompute-depth`` folder, checked against the caller's preprocessing.

    ``DepthMaps.open(out, preprocessing=prep)`` refuses (LaptnetError) a folder whose recorded
    preprocessing differs from ``prep``; iterate for samples in GT order, shard by shard (one shard
    in memory at a time), or ``get(token)`` for one sample.
    """

    def __init__(self, out, manifest: dict, factors, dtype):
        self.out = Path(out)
        self.manifest = manifest
        self.preprocessing = _recorded_preprocessing(self.out, manifest)
        self.cameras = tuple(manifest["cameras"])
        self.factors = tuple(factors)
        self.dtype = np.dtype(dtype)
        self._index = None
        self._cached = (None, None)

    @classmethod
    def open(cls, out, preprocessing=None, factors=None, dtype=np.float32, verify: bool = True) -> DepthMaps:
        """Open a finished folder: read the manifest, compare its preprocessing with ``preprocessing``
        (when given) and (by default) check every shard's sha256. ``factors`` None: all recorded."""
        manifest = read_manifest(out, FORMAT)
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

    def __len__(self) -> int:
        return int(self.manifest["rows"]) // len(self.cameras)

    def shape(self, factor: int) -> tuple[int, int, int]:
        f_h, f_w = self.preprocessing.final_dim
        return (len(self.cameras), f_h // factor, f_w // factor)

    def _read_shard(self, k: int) -> list:
        shard = self.manifest["shards"][k]
        path = self.out / shard["file"]
        columns = ["sample_token", "camera", "n_points"] + [f"depth_{d}" for d in self.factors]
        table = read_parquet_columns(path, columns)
        n_cams = len(self.cameras)
        if table.num_rows != shard["rows"] or table.num_rows % n_cams:
            raise LaptnetError(f"{path}: {table.num_rows} rows, the manifest says {shard['rows']}")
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
        return [
            DepthSample(tok, {d: maps[d][i] for d in self.factors}, counts[i]) for i, tok in enumerate(tokens)
        ]

    def _shard(self, k: int) -> list:
        if self._cached[0] != k:
            self._cached = (k, self._read_shard(k))
        return self._cached[1]

    def __iter__(self):
        for k in range(len(self.manifest["shards"])):
            yield from self._read_shard(k)

    def sample_tokens(self) -> list:
        """All sample tokens in row order (reads only the token column of each shard)."""
        return [tok for k in range(len(self.manifest["shards"])) for tok in self._tokens_of(k)]

    def _tokens_of(self, k: int) -> list:
        path = self.out / self.manifest["shards"][k]["file"]
        return read_parquet_columns(path, ["sample_token"]).column("sample_token").to_pylist()[:: len(self.cameras)]

    def get(self, sample_token: str) -> DepthSample:
        """The maps of one sample; its shard is read (and kept) whole."""
        if self._index is None:
            self._index = {
                tok: (k, i) for k in range(len(self.manifest["shards"])) for i, tok in enumerate(self._tokens_of(k))
            }
        if sample_token not in self._index:
            raise LaptnetError(f"{self.out}: no depth maps for sample {sample_token}")
        k, i = self._index[sample_token]
        return self._shard(k)[i]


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
