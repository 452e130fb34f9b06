"""The ``laptnet-coverage`` output (spec §6): count shards and their manifest, and their reader.

One folder: ``manifest.json`` plus Parquet shards, one row per sample in GT order: ``sample_token``
and per factor d ``count_<d>``: the lifted feature cells of all cameras per grid cell, uint16
little-endian (H, W) row-major, as ``binary``::

    cov = CoverageCounts.open("out/coverage")     # LaptnetError if unfinished, corrupt or of another kind
    cov.factors, cov.grid, cov.zbound, cov.reached, cov.tokens
    counts = cov.get(token)                       # {d: uint16 (H, W)}
    for token, counts in cov:                     # row order, one shard in memory at a time
        ...
"""

from __future__ import annotations

import numpy as np

from laptnet_cli.conventions import GridConfig
from laptnet_cli.errors import LaptnetError
from laptnet_cli.outputs import COVERAGE_KIND
from laptnet_cli.shards import ShardedReader, fixed_binary_values, read_parquet_columns

FORMAT = COVERAGE_KIND
DTYPE = "uint16-le"


class CoverageCounts(ShardedReader):
    """Reader of a ``laptnet coverage`` folder (the vocabulary of :class:`~laptnet_cli.shards.ShardedReader`):
    ``get(token)`` is ``{factor: uint16 (H, W)}``, grid[i, j] with i forward, j left (spec §2)."""

    FORMATS = (FORMAT,)
    WHAT = "counts"

    def __init__(self, out, manifest: dict):
        super().__init__(out, manifest)
        where = self.out / "manifest.json"
        self.grid = GridConfig.from_dict(manifest.get("grid"), str(where))
        self.zbound = tuple(manifest["grid"].get("zbound") or ())
        factors = manifest.get("downsample")
        if not isinstance(factors, list) or not factors or not all(
                isinstance(d, int) and not isinstance(d, bool) and d > 0 for d in factors):
            raise LaptnetError(f"{where}: key 'downsample' must be a list of factors, got {factors!r}")
        self.factors = tuple(factors)
        if manifest.get("dtype", DTYPE) != DTYPE:
            raise LaptnetError(f"{where}: key 'dtype': '{manifest['dtype']}' is not supported (this tool reads "
                               f"{DTYPE})")
        self.reached = manifest.get("reached") or {}

    def _shard_tokens(self, k: int) -> list:
        return read_parquet_columns(self._path(k), ["sample_token"]).column("sample_token").to_pylist()

    def _load(self, k: int) -> tuple:
        return read_count_shard(self._path(k), self.factors, self.grid)

    def _row(self, counts: dict, r: int) -> dict:
        return {d: np.array(counts[d][r], dtype=np.uint16) for d in self.factors}


def read_count_shard(path, factors, grid) -> tuple:
    """``(sample tokens, {d: uint16 (n, H, W)})`` of one count shard file, decoded: the reader's (a finished
    folder) and the stage's, which re-sums the shards an earlier run or another job wrote before any manifest."""
    table = read_parquet_columns(path, ["sample_token"] + [f"count_{d}" for d in factors])
    H, W = grid.H, grid.W
    counts = {d: fixed_binary_values(table.column(f"count_{d}"), 2 * H * W, path, f"count_{d}")
              .view("<u2").reshape(-1, H, W) for d in factors}
    return table.column("sample_token").to_pylist(), counts
