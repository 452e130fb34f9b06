"""Reading gen-gt output folders (spec §3): verify the manifest and checksums, index by sample token,
decode the packed grids. Iteration streams shard by shard; at most one shard is held in memory.

    gt = GroundTruth.open("out/gt")          # LaptnetError if unfinished, corrupt or not a GT folder
    gt.classes, gt.grid, len(gt), gt.tokens
    grids = gt.grids(token)                   # {class: bool (H, W)}
    for sample in gt:                         # GTSample(token, meta, grids), in row order
        ...
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from laptnet_cli.conventions import GridConfig
from laptnet_cli.errors import LaptnetError
from laptnet_cli.gt.stage import FORMAT, META_COLUMNS, PACKING, POPCOUNT
from laptnet_cli.shards import fixed_binary_values, read_parquet_columns


def unpack_grids(packed: np.ndarray, H: int, W: int) -> np.ndarray:  # noqa: N803 - the spec's names
    """Packed uint8 rows (N, ceil(H*W/8)) -> bool (N, H, W) (big-endian bits, row-major)."""
    packed = np.asarray(packed, dtype=np.uint8)
    flat = np.unpackbits(packed.reshape(len(packed), -1), axis=1, count=H * W)
    return flat.reshape(len(packed), H, W).astype(bool)


def read_shard(path, classes, nbytes: int, columns=None) -> dict:
    """One shard as ``{"meta": {column: list | int64 array}, "packed": {class: uint8 (N, nbytes)}}``.

    ``columns`` limits what is read (e.g. ``["sample_token"]``); classes not listed are skipped.
    """
    path = Path(path)
    wanted_meta = [c for c in META_COLUMNS if columns is None or c in columns]
    wanted_classes = [c for c in classes if columns is None or c in columns]
    meta, packed = {}, {}
    try:
        if path.suffix == ".parquet":
            table = read_parquet_columns(path, wanted_meta + wanted_classes)
            for name in wanted_meta:
                col = table.column(name)
                meta[name] = np.asarray(col.to_numpy(), dtype=np.int64) if name == "timestamp" else col.to_pylist()
            for name in wanted_classes:
                packed[name] = fixed_binary_values(table.column(name), nbytes, path, name)
        else:
            with np.load(path, allow_pickle=False) as npz:
                for name in wanted_meta:
                    value = npz[name]
                    meta[name] = value.astype(np.int64) if name == "timestamp" else value.tolist()
                for name in wanted_classes:
                    value = npz[name]
                    if value.dtype != np.uint8 or value.ndim != 2 or value.shape[1] != nbytes:
                        raise LaptnetError(f"{path}: '{name}' must be uint8 (N, {nbytes}), got {value.dtype} {value.shape}")
                    packed[name] = value
    except LaptnetError:
        raise
    except KeyError as exc:
        raise LaptnetError(f"{path}: missing column {exc}") from None
    except Exception as exc:  # pyarrow / zip errors on a damaged file
        raise LaptnetError(f"{path}: cannot read shard ({type(exc).__name__}: {exc})") from None
    return {"meta": meta, "packed": packed}


def shard_positives(path, classes, nbytes: int) -> np.ndarray:
    """Positive cells per class in one shard (popcount of the packed bytes; padding bits are 0)."""
    packed = read_shard(path, classes, nbytes, columns=list(classes))["packed"]
    return np.array([int(POPCOUNT[packed[name]].sum()) for name in classes], dtype=np.int64)


@dataclass(frozen=True)
class GTSample:
    """One row: its token, metadata columns and decoded grids."""

    token: str
    meta: dict
    grids: dict


class GroundTruth:
    """A finished gen-gt output folder, verified on open."""

    def __init__(self, out, manifest: dict):
        self.out = Path(out)
        self.manifest = manifest
        try:
            self.grid = GridConfig.from_dict(manifest["grid"])
            self.classes = tuple(manifest["classes"])
            self.min_visibility = int(manifest.get("min_visibility", 0))
        except (KeyError, TypeError, ValueError):
            raise LaptnetError(f"{self.out / 'manifest.json'}: missing or bad 'grid' / 'classes'") from None
        if manifest.get("packing", PACKING) != PACKING:
            raise LaptnetError(f"{self.out / 'manifest.json'}: unsupported packing '{manifest.get('packing')}'")
        self.H, self.W = self.grid.H, self.grid.W
        self.nbytes = (self.H * self.W + 7) // 8
        self.files = [self.out / s["file"] for s in manifest["shards"]]
        self._rows = [int(s["rows"]) for s in manifest["shards"]]
        self._index = None  # token -> (shard, row), built on first use
        self._tokens = None
        self._cached = (None, None)  # (shard number, read_shard result)

    @classmethod
    def open(cls, out, verify: bool = True) -> "GroundTruth":
        """Open ``out``: read the manifest and (by default) check every shard's sha256 against it."""
        from laptnet_cli.shards import read_manifest, verify_shards

        manifest = read_manifest(out, FORMAT)
        if verify:
            verify_shards(out, manifest)
        return cls(out, manifest)

    def __len__(self) -> int:
        return sum(self._rows)

    def _build_index(self) -> None:
        tokens, index = [], {}
        for k, path in enumerate(self.files):
            shard_tokens = read_shard(path, self.classes, self.nbytes, columns=["sample_token"])["meta"]["sample_token"]
            if len(shard_tokens) != self._rows[k]:
                raise LaptnetError(f"{path}: holds {len(shard_tokens)} rows, the manifest says {self._rows[k]}")
            for r, token in enumerate(shard_tokens):
                index[token] = (k, r)
            tokens.extend(shard_tokens)
        self._tokens, self._index = tokens, index

    @property
    def tokens(self) -> list:
        """Sample tokens in row order (scene name, then timestamp)."""
        if self._tokens is None:
            self._build_index()
        return list(self._tokens)

    def __contains__(self, token) -> bool:
        if self._index is None:
            self._build_index()
        return token in self._index

    def _shard(self, k: int) -> dict:
        if self._cached[0] != k:
            shard = read_shard(self.files[k], self.classes, self.nbytes)
            rows = len(shard["meta"]["sample_token"])
            if rows != self._rows[k]:
                raise LaptnetError(f"{self.files[k]}: holds {rows} rows, the manifest says {self._rows[k]}")
            self._cached = (k, shard)
        return self._cached[1]

    def _locate(self, token: str) -> tuple:
        if self._index is None:
            self._build_index()
        try:
            return self._index[token]
        except KeyError:
            raise LaptnetError(f"{self.out}: no sample {token}") from None

    def grids(self, token: str) -> dict:
        """``{class: bool (H, W)}`` of one sample (grid[i, j]: i forward, j left)."""
        k, r = self._locate(token)
        packed = self._shard(k)["packed"]
        return {name: unpack_grids(packed[name][r : r + 1], self.H, self.W)[0] for name in self.classes}

    def meta(self, token: str) -> dict:
        """The metadata columns of one sample (scene, location, timestamp, split, ...)."""
        k, r = self._locate(token)
        meta = self._shard(k)["meta"]
        return {name: (int(meta[name][r]) if name == "timestamp" else meta[name][r]) for name in META_COLUMNS}

    def iter_shards(self):
        """Yield ``(meta, {class: bool (N, H, W)})`` per shard, in row order."""
        for k in range(len(self.files)):
            shard = self._shard(k)
            yield shard["meta"], {name: unpack_grids(shard["packed"][name], self.H, self.W) for name in self.classes}

    def __iter__(self):
        for meta, grids in self.iter_shards():
            for r, token in enumerate(meta["sample_token"]):
                row = {name: (int(meta[name][r]) if name == "timestamp" else meta[name][r]) for name in META_COLUMNS}
                yield GTSample(token, row, {name: grids[name][r] for name in self.classes})
