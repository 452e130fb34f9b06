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
    pred.levels(token)                        # {class: uint8 q (H, W)} of a --probabilities folder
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

from laptnet_cli.conventions import RASTER_RULES, GridConfig, check_class_definitions, is_box_class
from laptnet_cli.errors import LaptnetError
from laptnet_cli.outputs import GT_KIND, PRED_KIND
from laptnet_cli.shards import (
    ShardedReader,
    fixed_binary_column,
    fixed_binary_values,
    int64_column,
    read_parquet_columns,
    stage_header,
    string_column,
)

GT_FORMAT, PRED_FORMAT = GT_KIND, PRED_KIND  # the manifest's "format" of ground truth and of predictions
#: The format names of folders in this layout: ground truth, and predictions (spec §7).
FORMATS = (GT_FORMAT, PRED_FORMAT)
PACKING = "packbits-msb-row-major"
#: The visibility columns (spec §3 Visibility): ``visibility_<class>`` per box class, H*W uint8 bytes
#: row-major, the highest visibility_token (1-4, 0 for an empty one) of the boxes that set the cell, 0 where none.
VISIBILITY_PACKING = "u8-row-major"
VISIBILITY_PREFIX = "visibility_"
#: Predictions saved with ``--probabilities``: per class q = floor(255 sigmoid(logit) + 0.5) (127 where the logit
#: is exactly 0, so that q >= 128 iff logit > 0; eval/thresholds.py), H*W uint8 bytes row-major.
PROBABILITY_PACKING = "u8-probability-row-major"
PACKINGS = (PACKING, PROBABILITY_PACKING)
#: q >= this iff logit > 0: a probability folder's default (logit > 0) grids.
DECISION_LEVEL = 128
META_COLUMNS = ("sample_token", "scene_token", "scene_name", "scene_description", "location", "timestamp", "split")
#: Shard format (``--format``) -> file extension.
SHARD_FORMATS = {"parquet": ".parquet", "npz": ".npz"}

#: popcount of every byte value, to count positive cells in packed grids without unpacking.
POPCOUNT = np.array([bin(v).count("1") for v in range(256)], dtype=np.int64)


def packed_positives(packed: np.ndarray) -> np.ndarray:
    """int64 (N,): positive cells of each packed grid row (N, nbytes), counted on the bytes (padding
    bits are 0): numpy's popcount where it has one (numpy >= 2; faster than counting the unpacked
    cells), else the byte table."""
    packed = np.asarray(packed, dtype=np.uint8)
    if hasattr(np, "bitwise_count"):
        return np.bitwise_count(packed).sum(axis=-1, dtype=np.int64)
    return POPCOUNT[packed].sum(axis=-1, dtype=np.int64)


def packed_bytes(grid: GridConfig, packing: str = PACKING) -> int:
    """Bytes of one grid: ``ceil(H * W / 8)`` packed, ``H * W`` for probabilities."""
    return grid.H * grid.W if packing == PROBABILITY_PACKING else (grid.H * grid.W + 7) // 8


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
                    format_name: str = GT_FORMAT, extra: dict | None = None, packing: str = PACKING,
                    visibility=None) -> dict:
    """The manifest's fixed keys (spec §3); also what decides whether a folder can be resumed.

    ``format_name`` is :data:`GT_FORMAT` or :data:`PRED_FORMAT`; ``extra`` adds keys after the GT
    ones (predictions: ``checkpoint`` and ``condition``); ``packing``: :data:`PROBABILITY_PACKING` for
    predictions saved with ``--probabilities``. ``visibility``: the box classes whose visibility
    columns the shards hold (gen-gt: every box class; None: none, as predictions).
    """
    _check_format_name(format_name)
    if packing not in PACKINGS or (packing == PROBABILITY_PACKING and format_name != PRED_FORMAT):
        raise ValueError(f"packing {packing!r} of a {format_name} folder")
    vis = list(visibility or ())
    header = {
        **stage_header(format_name, dataset, splits),
        "grid": grid.to_dict(),
        "classes": list(classes),
        "min_visibility": int(min_visibility),
        "packing": packing,
        "shard_format": shard_format,
        "columns": list(META_COLUMNS) + list(classes) + [VISIBILITY_PREFIX + c for c in vis],
    }
    if visibility is not None:
        header["visibility"] = {"classes": vis, "packing": VISIBILITY_PACKING}
    return {**header, **(extra or {})}


def meta_row(sample) -> dict:
    """The metadata columns of one sample (a :class:`laptnet_cli.nuscenes.Sample`)."""
    return {name: sample.token if name == "sample_token" else getattr(sample, name) for name in META_COLUMNS}


def meta_columns(rows) -> dict:
    """Rows of :func:`meta_row` -> ``{column: list}``, ``timestamp`` as an int64 array."""
    rows = list(rows)
    meta = {name: [row[name] for row in rows] for name in META_COLUMNS}
    meta["timestamp"] = np.asarray(meta["timestamp"], dtype=np.int64)
    return meta


def arrow_table(meta: dict, packed: dict, classes, visibility: dict | None = None):
    """The Parquet shard's table: metadata columns, one ``binary`` column per class, then one
    ``binary`` column ``visibility_<class>`` per box class (spec §3)."""
    import pyarrow as pa

    columns = {
        name: int64_column(meta[name]) if name == "timestamp" else string_column(meta[name]) for name in META_COLUMNS
    }
    for name in classes:
        columns[name] = fixed_binary_column(packed[name])
    for name, values in (visibility or {}).items():
        columns[VISIBILITY_PREFIX + name] = fixed_binary_column(values)
    return pa.table(columns)


def npz_members(meta: dict, packed: dict, classes, visibility: dict | None = None) -> dict:
    """The NPZ shard's arrays: string columns as fixed-width unicode, ``timestamp`` int64, packed uint8,
    visibility uint8 (N, H*W)."""
    members = {}
    for name in META_COLUMNS:
        members[name] = meta[name] if name == "timestamp" else np.asarray(meta[name], dtype=np.str_)
    for name in classes:
        members[name] = packed[name]
    for name, values in (visibility or {}).items():
        members[VISIBILITY_PREFIX + name] = values
    return members


def encode_shard(meta: dict, packed: dict, classes, shard_format: str = "parquet", visibility: dict | None = None):
    """One shard from metadata columns and packed grids (uint8 (N, ceil(H*W/8)) per class): the
    pyarrow Table (``parquet``) or the dict of arrays (``npz``) that :func:`write_shard` writes.
    ``visibility``: ``{box class: uint8 (N, H*W)}`` (gen-gt), None for none (predictions)."""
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
    for name, values in (visibility or {}).items():
        if values.dtype != np.uint8 or values.ndim != 2 or len(values) != rows:
            raise ValueError(f"visibility of {name}: expected uint8 ({rows}, H*W), got {values.dtype} {values.shape}")
    return (arrow_table if shard_format == "parquet" else npz_members)(meta, packed, classes, visibility)


def build_shard(meta: dict, grids: dict, classes, shard_format: str = "parquet", visibility: dict | None = None):
    """One shard, exactly as gen-gt writes it, from metadata columns (``{column: N values}``, see
    :data:`META_COLUMNS` and :func:`meta_columns`) and bool grids (``{class: (N, H, W)}``);
    ``visibility``: ``{box class: uint8 (N, H, W)}`` (None: no visibility columns, as predictions).

    Write it with ``write_shard(writer, i, shard, shard_format)`` into a :class:`ShardWriter`
    whose header is :func:`manifest_header`: that is also how predictions are written (spec §7).
    """
    vis = None if visibility is None else {
        name: np.ascontiguousarray(v, dtype=np.uint8).reshape(len(v), -1) for name, v in visibility.items()}
    return encode_shard(meta, {name: pack_grids(grids[name]) for name in classes}, classes, shard_format, vis)


def write_shard(writer, i: int, shard, shard_format: str = "parquet", skipped=None) -> dict:
    """Write shard ``i`` (from :func:`build_shard` / :func:`encode_shard`); returns its progress record.
    ``skipped``: samples of the shard left out (``--on-error skip``), recorded in the manifest."""
    extra = {"skipped": skipped} if skipped else {}
    return writer.write_table(i, shard, **extra) if shard_format == "parquet" else writer.write_npz(i, shard, **extra)


def _check_format_name(format_name: str) -> None:
    if format_name not in FORMATS:
        raise ValueError(f"format name must be one of {', '.join(FORMATS)}, got {format_name!r}")


def read_shard(path, classes, nbytes: int, columns=None, visibility=(), cells: int = 0) -> dict:
    """One shard as ``{"meta": {column: list | int64 array}, "packed": {class: uint8 (N, nbytes)},
    "visibility": {box class: uint8 (N, cells)}}``.

    ``columns`` limits what is read (e.g. ``["sample_token"]``); classes not listed are skipped.
    ``visibility``: the box classes whose ``visibility_<class>`` columns to read (each ``cells`` = H*W
    bytes a row); those not listed in ``columns`` (when given, by their column name) are skipped.
    """
    path = Path(path)
    wanted_meta = [c for c in META_COLUMNS if columns is None or c in columns]
    wanted_classes = [c for c in classes if columns is None or c in columns]
    wanted_vis = [c for c in visibility if columns is None or VISIBILITY_PREFIX + c in columns]
    meta, packed, vis = {}, {}, {}
    sizes = [(name, name, nbytes, packed) for name in wanted_classes]
    sizes += [(name, VISIBILITY_PREFIX + name, cells, vis) for name in wanted_vis]
    try:
        if path.suffix == ".parquet":
            if wanted_vis:  # a column GT written before them lacks: named in one line (pyarrow lists the schema)
                import pyarrow.parquet as pq

                absent = sorted(set(VISIBILITY_PREFIX + c for c in wanted_vis) - set(pq.read_schema(path).names))
                if absent:
                    raise LaptnetError(f"{path}: missing column '{absent[0]}'")
            table = read_parquet_columns(path, wanted_meta + [column for _, column, _, _ in sizes])
            for name in wanted_meta:
                col = table.column(name)
                meta[name] = np.asarray(col.to_numpy(), dtype=np.int64) if name == "timestamp" else col.to_pylist()
            for name, column, width, into in sizes:
                into[name] = fixed_binary_values(table.column(column), width, path, column)
        else:
            with np.load(path, allow_pickle=False) as npz:
                for name in wanted_meta:
                    value = npz[name]
                    meta[name] = value.astype(np.int64) if name == "timestamp" else value.tolist()
                for name, column, width, into in sizes:
                    value = npz[column]
                    if value.dtype != np.uint8 or value.ndim != 2 or value.shape[1] != width:
                        raise LaptnetError(f"{path}: '{column}' must be uint8 (N, {width}), got {value.dtype} "
                                           f"{value.shape}")
                    into[name] = value
    except LaptnetError:
        raise
    except KeyError as exc:
        raise LaptnetError(f"{path}: missing column {exc}") from None
    except Exception as exc:  # pyarrow / zip errors on a damaged file
        raise LaptnetError(f"{path}: cannot read shard ({type(exc).__name__}: {exc})") from None
    return {"meta": meta, "packed": packed, "visibility": vis}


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
        self.packing = manifest.get("packing", PACKING)
        if self.packing not in PACKINGS:
            raise LaptnetError(f"{where}: key 'packing': unsupported {self.packing!r} (this tool reads "
                               f"{' or '.join(PACKINGS)})")
        if self.packing == PROBABILITY_PACKING and self.format != PRED_FORMAT:
            raise LaptnetError(f"{where}: key 'packing': {PROBABILITY_PACKING} is for predictions ({PRED_FORMAT}), "
                               f"not a {self.format} folder")
        self.box_classes = box_classes(manifest, self.classes)
        self.visibility_classes = _visibility_classes(manifest, self.classes, self.box_classes, where)
        self.H, self.W = self.grid.H, self.grid.W
        self.nbytes = packed_bytes(self.grid, self.packing)

    @classmethod
    def open(cls, out, verify: bool = True, expected_format: str = GT_FORMAT) -> GroundTruth:
        """Open ``out``: read the manifest and (by default) check every shard's sha256 against it.

        ``expected_format``: :data:`GT_FORMAT` (gen-gt) or :data:`PRED_FORMAT` (eval's predictions).
        """
        return super().open(out, verify, expected_format)

    def _shard_tokens(self, k: int) -> list:
        return read_shard(self._path(k), self.classes, self.nbytes, columns=["sample_token"])["meta"]["sample_token"]

    def _load(self, k: int) -> tuple:
        # the grids only: the visibility columns (H*W bytes per box class and sample, 3 x 40 kB at 200 x 200)
        # are read when asked for (:meth:`visibility`), so training holds no more than before
        shard = read_shard(self._path(k), self.classes, self.nbytes)
        return shard["meta"]["sample_token"], shard

    def _visibility_shard(self, k: int) -> dict:
        """``{box class: uint8 (N, H*W)}`` of shard k, the last one kept (one shard of them in memory)."""
        held = getattr(self, "_vis_cached", (None, None))
        if held[0] != k:
            self._vis_cached = (None, None)
            vis = read_shard(self._path(k), self.classes, self.nbytes, columns=[VISIBILITY_PREFIX + c for c in
                             self.visibility_classes], visibility=self.visibility_classes,
                             cells=self.H * self.W)["visibility"]
            self._vis_cached = held = (k, vis)
        return held[1]

    def _row(self, shard: dict, r: int) -> dict:
        return {name: self.decode(shard["packed"][name][r : r + 1])[0] for name in self.classes}

    @property
    def probabilities(self) -> bool:
        """Whether the folder holds probability levels q (``--probabilities``), not bits."""
        return self.packing == PROBABILITY_PACKING

    def decode(self, raw: np.ndarray) -> np.ndarray:
        """Rows of stored bytes (N, nbytes) -> bool (N, H, W): the bits, or of a probability folder the default
        decision q >= 128 (logit > 0)."""
        if self.probabilities:
            return self.decode_levels(raw) >= DECISION_LEVEL
        return unpack_grids(raw, self.H, self.W)

    def decode_levels(self, raw: np.ndarray) -> np.ndarray:
        """Rows of a probability folder's bytes (N, H*W) -> uint8 q (N, H, W); LaptnetError for a binary folder."""
        if not self.probabilities:
            raise LaptnetError(f"{self.out}: holds binary grids ({self.packing}), not probabilities (eval "
                               "--save-predictions DIR --probabilities)")
        return np.asarray(raw, np.uint8).reshape(len(raw), self.H, self.W)

    def grids(self, token: str) -> dict:
        """``{class: bool (H, W)}`` of one sample (grid[i, j]: i forward, j left): :meth:`get`. A probability
        folder gives its default decision (q >= 128, i.e. logit > 0); :meth:`levels` gives q."""
        return self.get(token)

    def require_visibility(self, option: str) -> None:
        """LaptnetError unless the folder holds the visibility columns of every box class (spec §3): GT
        written before they existed (or predictions) cannot give ``option`` its ignore mask."""
        missing = [c for c in self.box_classes if c not in self.visibility_classes]
        if missing:
            raise LaptnetError(f"{option}: {self.out} has no visibility columns for {', '.join(missing)} (written "
                               "before gen-gt recorded them); rerun laptnet gen-gt to make them")

    def visibility(self, token: str) -> dict:
        """``{box class: uint8 (H, W)}`` of one sample: the highest visibility level (1-4, 0 for an empty
        token) of the boxes that set each cell, 0 where none (spec §3); only the classes of
        :attr:`visibility_classes` (none for a folder written without them)."""
        k, r = self._locate(token)
        if not self.visibility_classes:
            return {}
        vis = self._visibility_shard(k)
        return {name: vis[name][r].reshape(self.H, self.W) for name in self.visibility_classes}

    def levels(self, token: str) -> dict:
        """``{class: uint8 q (H, W)}`` of one sample of a probability folder (p ~ q / 255)."""
        k, r = self._locate(token)
        packed = self._shard(k)[1]["packed"]
        return {name: self.decode_levels(packed[name][r : r + 1])[0] for name in self.classes}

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

    def iter_shards(self, visibility: bool = False):
        """Yield ``(meta, {class: bool (N, H, W)})`` per shard, in row order (:meth:`decode`); ``visibility``:
        ``(meta, grids, {box class: uint8 (N, H, W)})``."""
        for k in range(len(self.manifest["shards"])):
            shard = self._read(k)[1]
            grids = {name: self.decode(shard["packed"][name]) for name in self.classes}
            if not visibility:
                yield shard["meta"], grids
                continue
            vis = self._visibility_shard(k) if self.visibility_classes else {}
            yield shard["meta"], grids, {name: v.reshape(-1, self.H, self.W) for name, v in vis.items()}

    def problems(self) -> list:
        """:meth:`ShardedReader.problems`, then the visibility columns (spec §3): one for every box class,
        levels 0-4, and 0 wherever the class grid is 0 (a level > 0 comes from a box that sets the cell).
        (A set cell of level 0 is a box with an empty visibility token, which only the dataset can tell.)"""
        problems = super().problems()
        if problems or self.visibility_classes == () and "visibility" not in self.manifest:
            return problems  # a folder written before the columns existed (predictions, old GT) holds none
        where = self.out / "manifest.json"
        missing = [c for c in self.box_classes if c not in self.visibility_classes]
        if missing:
            problems.append(f"{where}: key 'visibility': no visibility column for the box class(es) "
                            f"{', '.join(missing)}")
        for k in range(len(self.manifest["shards"])):
            shard = self._read(k)[1]
            try:
                levels = self._visibility_shard(k) if self.visibility_classes else {}
            except LaptnetError as exc:  # a column the manifest names is missing, or not H*W bytes a row
                problems.append(str(exc))
                continue
            for name in self.visibility_classes:
                vis = levels[name]
                grid = self.decode(shard["packed"][name]).reshape(len(vis), -1)
                path = f"{self._path(k)}: column '{VISIBILITY_PREFIX}{name}'"
                if vis.size and int(vis.max()) > 4:
                    problems.append(f"{path}: levels up to {int(vis.max())}, expected 0-4")
                stray = int(((vis > 0) & ~grid).sum())
                if stray:
                    problems.append(f"{path}: {stray} cell(s) with a visibility level where the class grid is 0")
        return problems


def box_classes(manifest: dict, classes) -> tuple:
    """The box classes of a folder (spec §3), in class order: by the manifest's ``class_definitions`` where it
    defines a class, else by name (:func:`laptnet_cli.conventions.is_box_class`)."""
    definitions = manifest.get("class_definitions")
    definitions = definitions if isinstance(definitions, dict) else {}
    return tuple(c for c in classes if is_box_class(c, definitions.get(c)))


def _visibility_classes(manifest: dict, classes, boxes, where) -> tuple:
    """The manifest's ``visibility.classes`` (spec §3), checked; () for a folder written without the key."""
    block = manifest.get("visibility")
    if block is None:
        return ()
    if not isinstance(block, dict) or block.get("packing") != VISIBILITY_PACKING or not isinstance(
            block.get("classes"), list):
        raise LaptnetError(f"{where}: key 'visibility' must be {{\"classes\": [...], \"packing\": "
                           f"\"{VISIBILITY_PACKING}\"}}, got {block!r}")
    names = block["classes"]
    wrong = [c for c in names if c not in classes or c not in boxes]
    if wrong or len(set(names)) != len(names):
        raise LaptnetError(f"{where}: key 'visibility.classes': {names!r} must be distinct box classes of 'classes'")
    return tuple(names)
