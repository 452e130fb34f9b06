"""The on-disk ground-truth format (spec §3), written by gen-gt and, as predictions, by eval (spec §7).

One folder: ``manifest.json`` plus shards ``part-00000.parquet`` (or ``.npz``), one row per
sample: the metadata columns :data:`META_COLUMNS`, then per class ``numpy.packbits`` of the
row-major bool (H, W) grid. Predictions (``eval --save-predictions``) are the same format with
``"format": "laptnet-pred"`` and the manifest keys ``checkpoint`` and ``condition`` added; the
writing side is :func:`manifest_header` + :func:`build_shard` + :func:`write_shard` for both,
the reading side :class:`GroundTruth`::

    gt = GroundTruth.open("out/gt")          # LaptnetError if unfinished, corrupt or not a GT folder
    gt.classes, gt.grid, len(gt), gt.tokens
    grids = gt.get(token)                     # {class: bool (H, W)} (also gt.grids(token)); gt.meta(token)
    for token, grids in gt:                   # in row order
        ...
    pred = GroundTruth.open("out/pred", expected_format=PRED_FORMAT)

Iteration streams shard by shard; at most one shard is held in memory. The vocabulary (open,
tokens, get, iteration, problems) is :class:`laptnet_cli.shards.ShardedReader`'s, as for depth
and coverage.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from laptnet_cli.conventions import RASTER_RULES, GridConfig, check_class_definitions
from laptnet_cli.errors import LaptnetError
from laptnet_cli.shards import (
    ShardedReader,
    fixed_binary_column,
    fixed_binary_values,
    int64_column,
    read_parquet_columns,
    stage_header,
    string_column,
)

GT_FORMAT = "laptnet-gt"
PRED_FORMAT = "laptnet-pred"
#: The format names of folders in this layout: ground truth, and predictions (spec §7).
FORMATS = (GT_FORMAT, PRED_FORMAT)
PACKING = "packbits-msb-row-major"
META_COLUMNS = ("sample_token", "scene_token", "scene_name", "scene_description", "location", "timestamp", "split")
#: Shard format (``--format``) -> file extension.
SHARD_FORMATS = {"parquet": ".parquet", "npz": ".npz"}

#: popcount of every byte value, to count positive cells in packed grids without unpacking.
POPCOUNT = np.array([bin(v).count("1") for v in range(256)], dtype=np.int64)


def packed_positives(packed: np.ndarray) -> np.ndarray:
    """int64 (N,): positive cells of each packed grid row (N, nbytes), counted on the bytes (padding
    bits are 0): numpy's popcount where it has one (numpy >= 2; 7x faster here than counting the
    unpacked cells), else the byte table."""
    packed = np.asarray(packed, dtype=np.uint8)
    if hasattr(np, "bitwise_count"):
        return np.bitwise_count(packed).sum(axis=-1, dtype=np.int64)
    return POPCOUNT[packed].sum(axis=-1, dtype=np.int64)


def packed_bytes(grid: GridConfig) -> int:
    """Bytes of one packed grid: ``ceil(H * W / 8)``."""
    return (grid.H * grid.W + 7) // 8


def pack_grid(grid: np.ndarray) -> np.ndarray:
    """``numpy.packbits`` of the row-major flattened bool grid (big-endian bit order, spec §3)."""
    return np.packbits(np.asarray(grid, dtype=bool).reshape(-1))


def pack_grids(grids: np.ndarray) -> np.ndarray:
    """Bool (N, H, W) -> uint8 (N, ceil(H*W/8)): :func:`pack_grid` of every row."""
    grids = np.asarray(grids, dtype=bool)
    return np.packbits(grids.reshape(len(grids), int(np.prod(grids.shape[1:]))), axis=1)


def unpack_grids(packed: np.ndarray, H: int, W: int) -> np.ndarray:
    """Packed uint8 rows (N, ceil(H*W/8)) -> bool (N, H, W) (big-endian bits, row-major)."""
    packed = np.asarray(packed, dtype=np.uint8)
    flat = np.unpackbits(packed.reshape(len(packed), -1), axis=1, count=H * W)
    return flat.reshape(len(packed), H, W).astype(bool)


def manifest_header(dataset, splits, classes, grid: GridConfig, min_visibility: int, shard_format: str,
                    format_name: str = GT_FORMAT, extra: dict | None = None) -> dict:
    """The manifest's fixed keys (spec §3); also what decides whether a folder can be resumed.

    ``format_name`` is :data:`GT_FORMAT` or :data:`PRED_FORMAT`; ``extra`` adds keys after the GT
    ones (predictions: ``checkpoint`` and ``condition``).
    """
    _check_format_name(format_name)
    return {
        **stage_header(format_name, dataset, splits),
        "grid": grid.to_dict(),
        "classes": list(classes),
        "min_visibility": int(min_visibility),
        "packing": PACKING,
        "shard_format": shard_format,
        "columns": list(META_COLUMNS) + list(classes),
        **(extra or {}),
    }


def meta_row(sample) -> dict:
    """The metadata columns of one sample (a :class:`laptnet_cli.nuscenes.Sample`)."""
    return {name: sample.token if name == "sample_token" else getattr(sample, name) for name in META_COLUMNS}


def meta_columns(rows) -> dict:
    """Rows of :func:`meta_row` -> ``{column: list}``, ``timestamp`` as an int64 array."""
    rows = list(rows)
    meta = {name: [row[name] for row in rows] for name in META_COLUMNS}
    meta["timestamp"] = np.asarray(meta["timestamp"], dtype=np.int64)
    return meta


def arrow_table(meta: dict, packed: dict, classes):
    """The Parquet shard's table: metadata columns, then one ``binary`` column per class (spec §3)."""
    import pyarrow as pa

    columns = {
        name: int64_column(meta[name]) if name == "timestamp" else string_column(meta[name]) for name in META_COLUMNS
    }
    for name in classes:
        columns[name] = fixed_binary_column(packed[name])
    return pa.table(columns)


def npz_members(meta: dict, packed: dict, classes) -> dict:
    """The NPZ shard's arrays: string columns as fixed-width unicode, ``timestamp`` int64, packed uint8."""
    members = {}
    for name in META_COLUMNS:
        members[name] = meta[name] if name == "timestamp" else np.asarray(meta[name], dtype=np.str_)
    for name in classes:
        members[name] = packed[name]
    return members


def encode_shard(meta: dict, packed: dict, classes, shard_format: str = "parquet"):
    """One shard from metadata columns and packed grids (uint8 (N, ceil(H*W/8)) per class): the
    pyarrow Table (``parquet``) or the dict of arrays (``npz``) that :func:`write_shard` writes."""
    if shard_format not in SHARD_FORMATS:
        raise LaptnetError(f"--format: expected parquet or npz, got '{shard_format}'")
    meta = dict(meta)
    meta["timestamp"] = np.asarray(meta["timestamp"], dtype=np.int64)
    rows = len(meta["sample_token"])
    for name in META_COLUMNS:
        if len(meta[name]) != rows:
            raise ValueError(f"meta column {name} has {len(meta[name])} rows, sample_token {rows}")
    for name in classes:
        if packed[name].dtype != np.uint8 or packed[name].ndim != 2 or len(packed[name]) != rows:
            raise ValueError(f"packed grids of {name}: expected uint8 ({rows}, nbytes), got {packed[name].shape}")
    return (arrow_table if shard_format == "parquet" else npz_members)(meta, packed, classes)


def build_shard(meta: dict, grids: dict, classes, shard_format: str = "parquet"):
    """One shard, exactly as gen-gt writes it, from metadata columns (``{column: N values}``, see
    :data:`META_COLUMNS` and :func:`meta_columns`) and bool grids (``{class: (N, H, W)}``).

    Write it with ``write_shard(writer, i, shard, shard_format)`` into a :class:`ShardWriter`
    whose header is :func:`manifest_header`: that is also how predictions are written (spec §7).
    """
    return encode_shard(meta, {name: pack_grids(grids[name]) for name in classes}, classes, shard_format)


def write_shard(writer, i: int, shard, shard_format: str = "parquet", skipped=None) -> dict:
    """Write shard ``i`` (from :func:`build_shard` / :func:`encode_shard`); returns its progress record.
    ``skipped``: samples of the shard left out (``--on-error skip``), recorded in the manifest."""
    extra = {"skipped": skipped} if skipped else {}
    return writer.write_table(i, shard, **extra) if shard_format == "parquet" else writer.write_npz(i, shard, **extra)


def _check_format_name(format_name: str) -> None:
    if format_name not in FORMATS:
        raise ValueError(f"format name must be one of {', '.join(FORMATS)}, got {format_name!r}")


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
                        raise LaptnetError(f"{path}: '{name}' must be uint8 (N, {nbytes}), got {value.dtype} "
                                           f"{value.shape}")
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
    return np.array([int(packed_positives(packed[name]).sum()) for name in classes], dtype=np.int64)


class GroundTruth(ShardedReader):
    """A finished gen-gt (or predictions) output folder, verified on open (the vocabulary of
    :class:`~laptnet_cli.shards.ShardedReader`; ``get(token)`` / ``grids(token)``: ``{class: bool (H, W)}``)."""

    FORMATS = FORMATS
    WHAT = "grids"

    def __init__(self, out, manifest: dict):
        super().__init__(out, manifest)
        where = self.out / "manifest.json"
        self.grid = GridConfig.from_dict(manifest.get("grid"), str(where))
        classes = manifest.get("classes")
        if not isinstance(classes, list) or not classes or not all(isinstance(c, str) and c for c in classes):
            raise LaptnetError(f"{where}: key 'classes' must be a non-empty list of class names, got {classes!r}")
        self.classes = tuple(classes)
        if "class_definitions" in manifest:  # gen-gt's (spec §3); older folders and predictions have none
            check_class_definitions(manifest["class_definitions"], self.classes, str(where))
        self.class_definitions = manifest.get("class_definitions")
        min_visibility = manifest.get("min_visibility", 0)
        if isinstance(min_visibility, bool) or not isinstance(min_visibility, int) or min_visibility < 0:
            raise LaptnetError(f"{where}: key 'min_visibility' must be a whole number >= 0, got {min_visibility!r}")
        self.min_visibility = min_visibility
        self.raster_rule = manifest.get("raster_rule", "exact")  # written by gen-gt only for the field rule
        if self.raster_rule not in RASTER_RULES:
            raise LaptnetError(f"{where}: key 'raster_rule': unknown '{self.raster_rule}' (this tool draws "
                               f"{' or '.join(RASTER_RULES)})")
        if manifest.get("packing", PACKING) != PACKING:
            raise LaptnetError(f"{where}: key 'packing': unsupported '{manifest.get('packing')}' (this tool reads "
                               f"{PACKING})")
        self.H, self.W = self.grid.H, self.grid.W
        self.nbytes = packed_bytes(self.grid)

    @classmethod
    def open(cls, out, verify: bool = True, expected_format: str = GT_FORMAT) -> GroundTruth:
        """Open ``out``: read the manifest and (by default) check every shard's sha256 against it.

        ``expected_format``: :data:`GT_FORMAT` (gen-gt) or :data:`PRED_FORMAT` (eval's predictions).
        """
        return super().open(out, verify, expected_format)

    def _shard_tokens(self, k: int) -> list:
        return read_shard(self._path(k), self.classes, self.nbytes, columns=["sample_token"])["meta"]["sample_token"]

    def _load(self, k: int) -> tuple:
        shard = read_shard(self._path(k), self.classes, self.nbytes)
        return shard["meta"]["sample_token"], shard

    def _row(self, shard: dict, r: int) -> dict:
        return {name: unpack_grids(shard["packed"][name][r : r + 1], self.H, self.W)[0] for name in self.classes}

    def grids(self, token: str) -> dict:
        """``{class: bool (H, W)}`` of one sample (grid[i, j]: i forward, j left): :meth:`get`."""
        return self.get(token)

    def meta(self, token: str) -> dict:
        """The metadata columns of one sample (scene, location, timestamp, split, ...)."""
        k, r = self._locate(token)
        meta = self._shard(k)[1]["meta"]
        return {name: (int(meta[name][r]) if name == "timestamp" else meta[name][r]) for name in META_COLUMNS}

    def classes_without_positives(self, classes, tokens) -> list:
        """The classes with no positive cell in the rows of ``tokens`` (popcount of the packed bytes,
        shard by shard, stopping once every class has one: usually after the first shard)."""
        wanted, left = set(tokens), list(classes)
        for k in range(len(self.manifest["shards"])):
            if not left:
                break
            shard = read_shard(self._path(k), left, self.nbytes, columns=["sample_token", *left])
            rows = np.fromiter((t in wanted for t in shard["meta"]["sample_token"]), bool)
            if rows.any():
                left = [c for c in left if not packed_positives(shard["packed"][c][rows]).any()]
        return left

    def iter_shards(self):
        """Yield ``(meta, {class: bool (N, H, W)})`` per shard, in row order."""
        for k in range(len(self.manifest["shards"])):
            shard = self._read(k)[1]
            yield shard["meta"], {name: unpack_grids(shard["packed"][name], self.H, self.W) for name in self.classes}
