"""``eval --save-predictions``: predicted grids in the GT format (spec §7), streamed shard by shard."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from laptnet_cli.errors import LaptnetError
from laptnet_cli.outputs import PRED_SET_KIND  # a folder of one sub-folder per checkpoint (spec §8)


def check_prediction_folder(out, n_ckpts: int, inputs, overwrite: bool) -> None:
    """``--save-predictions``: a new or empty folder, or (with ``--overwrite``) predictions of an earlier
    eval of as many checkpoints; never an input, never a folder of another kind."""
    from laptnet_cli.gt.format import PRED_FORMAT
    from laptnet_cli.outputs import check_output_folder

    kind = PRED_FORMAT if n_ckpts == 1 else PRED_SET_KIND
    path = check_output_folder(out, kind, "--save-predictions", inputs, overwrite, command="eval")
    subs = [] if kind == PRED_FORMAT or not path.is_dir() else sorted(p for p in path.iterdir() if p.name != ".laptnet")
    for sub in subs:
        check_output_folder(sub, PRED_FORMAT, "--save-predictions", inputs, overwrite, command="eval")
    finished = [p for p in ([path] if kind == PRED_FORMAT else subs) if (p / "manifest.json").exists()]
    if finished and not overwrite:  # an interrupted eval's folder holds nothing finished: replaced as it is
        raise LaptnetError(f"--save-predictions {out}: holds the predictions of an earlier eval; pass --overwrite "
                           "to replace them or choose a new folder (nothing was written)")


def prediction_folder(out, n_ckpts: int, k: int, ckpt: dict) -> Path:
    """Where checkpoint ``k``'s predictions go: DIR itself for one checkpoint, else DIR/<k>-<model>/."""
    return Path(out) if n_ckpts == 1 else Path(out) / f"{k}-{ckpt.get('model', 'model')}"


class PredictionWriter:
    """``--save-predictions DIR``: predicted grids in the GT format (spec §7), one row per sample,
    streamed: a shard of :data:`SHARD_SIZE` samples is written as soon as its predictions are in
    (the loader yields samples in order), so memory stays flat in the number of samples.

    One checkpoint writes DIR itself; several write DIR/<k>-<model>/ each. ``probabilities``
    (``--probabilities``): ``add`` is given q uint8 (B, n, H, W) (eval/thresholds.py), stored as H*W bytes
    row-major (packing ``u8-probability-row-major``), not bool grids.
    """

    SHARD_SIZE = 1000

    def __init__(self, out, n_ckpts, k, ckpt, path, gt, conditions, samples, dataset=None, split=None,
                 probabilities: bool = False, dropped_cameras=()):
        self.enabled = out is not None
        if not self.enabled:
            return
        from laptnet_cli.eval.thresholds import PROBABILITY_RULE
        from laptnet_cli.gt.format import PACKING, PRED_FORMAT, PROBABILITY_PACKING, manifest_header
        from laptnet_cli.shards import ShardWriter, plan_shards

        self.probabilities = bool(probabilities)
        target = prediction_folder(out, n_ckpts, k, ckpt)
        self.classes = tuple(ckpt["classes"])
        self.samples = samples
        self.grid = gt.grid
        self.plan = plan_shards([s.token for s in samples], self.SHARD_SIZE)
        header = manifest_header(
            dataset,
            None if split in (None, "all") else [split],
            self.classes,
            gt.grid,
            gt.min_visibility,
            "parquet",
            format_name=PRED_FORMAT,
            extra={
                "checkpoint": str(Path(path).resolve()),
                "condition": ",".join(conditions),
                "step": int(ckpt["step"]),
                "raster_rule": gt.manifest.get("raster_rule", "exact"),
                **({"probability": PROBABILITY_RULE} if self.probabilities else {}),
                **({"dropped_cameras": list(dropped_cameras)} if dropped_cameras else {}),  # eval --drop-cameras
            },
            packing=PROBABILITY_PACKING if self.probabilities else PACKING,
        )
        self.writer = ShardWriter(target, header, ".parquet", self.plan, overwrite=True)
        self.buffer = {}  # sample index -> (n, H, W) bool, or None for a skipped sample
        self.next_shard = 0

    def skip(self, idx) -> None:
        """Samples that failed to load (``--on-error skip``): left out of their shard."""
        if self.enabled and len(idx):
            for i in idx:
                self.buffer[int(i)] = None
            self._flush()

    def add(self, idx, pred) -> None:
        if not self.enabled:
            return
        for i, grids in zip(idx.tolist(), pred, strict=True):
            self.buffer[i] = grids
        self._flush()

    def _flush(self) -> None:
        while self.next_shard < len(self.plan):
            first = self.next_shard * self.SHARD_SIZE
            rows = range(first, first + len(self.plan[self.next_shard]))
            if not all(i in self.buffer for i in rows):
                break
            self._write(self.next_shard, rows)
            self.next_shard += 1

    def _write(self, k: int, rows) -> None:
        from laptnet_cli.gt.format import build_shard, encode_shard, meta_columns, meta_row, write_shard

        grids_of = {i: self.buffer.pop(i) for i in rows}
        kept = [i for i in rows if grids_of[i] is not None]
        skipped = [{"sample_token": self.samples[i].token, "reason": "its images failed to load (see the report)"}
                   for i in rows if grids_of[i] is None]
        h, w = self.grid.H, self.grid.W
        dtype = np.uint8 if self.probabilities else bool
        stack = np.stack([grids_of[i] for i in kept]) if kept else np.zeros((0, len(self.classes), h, w), dtype)
        meta = meta_columns(meta_row(self.samples[i]) for i in kept)
        if self.probabilities:  # q as H*W bytes, row-major
            raw = {name: np.ascontiguousarray(stack[:, j], np.uint8).reshape(len(kept), h * w)
                   for j, name in enumerate(self.classes)}
            shard = encode_shard(meta, raw, self.classes, "parquet")
        else:
            shard = build_shard(meta, {name: stack[:, j] for j, name in enumerate(self.classes)}, self.classes,
                                "parquet")
        write_shard(self.writer, k, shard, "parquet", skipped=skipped)

    def finish(self) -> None:
        if self.enabled:
            if self.next_shard != len(self.plan):
                raise LaptnetError(f"{self.writer.out_dir}: not every prediction arrived (internal error)")
            self.writer.finalize()
