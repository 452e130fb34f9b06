"""Dataset-level IoU (spec §5): sums of intersections over sums of unions, never a mean of
per-sample IoUs; a prediction is positive where its logit is > 0.

:class:`IoUCounts` is the one accumulator of the package (validation, eval, score, coverage): exact
int64 counts per (row, region, class), where a row is a set of samples (a scene condition) and a
region a set of cells (the whole grid, range bands). Counts are integer sums of bool cells and int64
products, never float arithmetic: a float32 sum rounds beyond 2^24 cells, which a val split passes.
"""

from __future__ import annotations

import numpy as np


def _is_torch(x) -> bool:
    return type(x).__module__.startswith("torch")


def reduce_sum(values: np.ndarray) -> np.ndarray:
    """int64 ``values`` summed over the ranks of torch.distributed when it is initialised (else as they are);
    the tensor goes through the GPU under NCCL, which reduces only CUDA tensors."""
    values = np.asarray(values, dtype=np.int64)
    try:
        import torch.distributed as tdist
    except ImportError:
        return values
    if not (tdist.is_available() and tdist.is_initialized()):
        return values
    import torch

    device = torch.device("cuda", torch.cuda.current_device()) if tdist.get_backend() == "nccl" else "cpu"
    tensor = torch.from_numpy(np.ascontiguousarray(values)).to(device)
    tdist.all_reduce(tensor, op=tdist.ReduceOp.SUM)
    return tensor.cpu().numpy().astype(np.int64)


class IoUCounts:
    """int64 intersection, union and GT-positive counts per (row, region, class).

    ``add(pred, true, rows_of, regions)``: ``pred``, ``true`` bool (B, C, H, W), torch (any device)
    or numpy; ``rows_of`` (B, rows) 0/1, the rows each sample counts in (None: row 0 only, and
    ``rows`` must be 1); ``regions`` bool (regions, H, W), region 0 the whole grid (None: the whole
    grid only, and ``regions`` must be 1). The cells are counted on the arrays' device, per sample;
    the (B, regions, classes) counts are then added to the rows with an int64 product.
    """

    def __init__(self, rows: int, regions: int, classes: int):
        shape = (int(rows), int(regions), int(classes))
        if min(shape) < 1:
            raise ValueError(f"IoUCounts: rows, regions and classes must be >= 1, got {shape}")
        self.inter = np.zeros(shape, np.int64)
        self.union = np.zeros(shape, np.int64)
        self.positives = np.zeros(shape, np.int64)
        self.ignored = np.zeros(shape, np.int64)  # cells left out by an ignore mask (``add(..., ignore)``)

    @property
    def shape(self) -> tuple:
        return self.inter.shape

    def add(self, pred, true, rows_of=None, regions=None, ignore=None) -> None:
        """``ignore`` (optional, bool like ``pred``): cells left out of every count, for prediction and label
        alike (``eval --min-visibility``'s mask); they are counted in :attr:`ignored`."""
        rows, n_regions, classes = self.shape
        if _is_torch(pred) or _is_torch(true) or _is_torch(ignore):
            import torch

            device = next(x.device for x in (pred, true, ignore) if _is_torch(x))
            pred, true = (torch.as_tensor(x, device=device) for x in (pred, true))
            if regions is not None:
                regions = torch.as_tensor(regions, device=device)
            if ignore is not None:
                ignore = torch.as_tensor(ignore, device=device)
        if pred.dtype != true.dtype or str(pred.dtype) not in ("bool", "torch.bool"):
            raise ValueError(f"IoUCounts.add: pred and true must be bool, got {pred.dtype} and {true.dtype}")
        if pred.ndim != 4 or tuple(pred.shape) != tuple(true.shape) or pred.shape[1] != classes:
            raise ValueError(f"IoUCounts.add: pred and true must be bool (B, {classes}, H, W), got "
                             f"{tuple(pred.shape)} and {tuple(true.shape)}")
        batch, _, h, w = pred.shape
        if regions is None:
            if n_regions != 1:
                raise ValueError(f"IoUCounts.add: {n_regions} regions counted, no region masks given")
        elif tuple(regions.shape) != (n_regions, h, w) or str(regions.dtype) not in ("bool", "torch.bool"):
            raise ValueError(f"IoUCounts.add: regions must be bool ({n_regions}, {h}, {w}), got {regions.dtype} "
                             f"{tuple(regions.shape)}")
        elif not bool(regions[0].all()):
            raise ValueError("IoUCounts.add: region 0 must be the whole grid")
        if rows_of is None:
            if rows != 1:
                raise ValueError(f"IoUCounts.add: {rows} rows counted, no row membership given")
            rows_of = np.ones((batch, 1), np.int64)
        rows_of = rows_of.cpu().numpy() if _is_torch(rows_of) else np.asarray(rows_of)
        if rows_of.shape != (batch, rows) or not np.isin(rows_of, (0, 1)).all():
            raise ValueError(f"IoUCounts.add: rows_of must be 0/1 of shape ({batch}, {rows}), got {rows_of.shape}")
        rows_of = rows_of.astype(np.int64)
        parts = []
        if ignore is not None:
            if tuple(ignore.shape) != tuple(pred.shape) or str(ignore.dtype) not in ("bool", "torch.bool"):
                raise ValueError(f"IoUCounts.add: ignore must be bool {tuple(pred.shape)}, got {ignore.dtype} "
                                 f"{tuple(ignore.shape)}")
            pred, true = pred & ~ignore, true & ~ignore
            parts.append((self.ignored, ignore))
        parts += [(self.inter, pred & true), (self.union, pred | true), (self.positives, true)]
        for total, cells in parts:
            total += np.einsum("br,bkc->rkc", rows_of, _region_counts(cells, regions))  # int64 x int64: exact

    def merge(self, other: IoUCounts) -> IoUCounts:
        """A new IoUCounts of both sums (the same shape)."""
        if other.shape != self.shape:
            raise ValueError(f"IoUCounts.merge: shapes {self.shape} and {other.shape} differ")
        out = IoUCounts(*self.shape)
        for name in ("inter", "union", "positives", "ignored"):
            setattr(out, name, getattr(self, name) + getattr(other, name))
        return out

    def all_reduce(self) -> IoUCounts:
        """Sum the counts of every rank in place (torch.distributed SUM when initialised, else a no-op); self."""
        total = reduce_sum(np.stack([self.inter, self.union, self.positives, self.ignored]))
        self.inter, self.union, self.positives, self.ignored = (np.ascontiguousarray(a) for a in total)
        return self

    def iou(self) -> np.ndarray:
        """float64 (rows, regions, classes): intersection / union, nan where the union is 0."""
        out = np.full(self.shape, np.nan)
        np.divide(self.inter, self.union, out=out, where=self.union > 0)
        return out

    def by_class(self, classes, row: int = 0, region: int = 0) -> dict:
        """``{class: intersection / union}`` of (row, region), None where the union is 0."""
        values = self.iou()[row, region]
        return {name: (None if np.isnan(v) else float(v)) for name, v in zip(classes, values, strict=True)}

    def mean_iou(self, row: int = 0, region: int = 0) -> float | None:
        """Mean over the classes with a defined IoU in (row, region); None when none is."""
        values = self.iou()[row, region]
        values = values[~np.isnan(values)]
        return float(np.mean(values)) if len(values) else None


def _region_counts(cells, regions) -> np.ndarray:
    """int64 (B, regions, C): the True cells of bool (B, C, H, W) inside each region (region 0: all)."""
    if _is_torch(cells):
        import torch

        per = [cells.sum(dim=(2, 3), dtype=torch.int64)]
        per += [] if regions is None else [(cells & m).sum(dim=(2, 3), dtype=torch.int64) for m in regions[1:]]
        return torch.stack(per, dim=1).cpu().numpy()
    per = [cells.sum(axis=(2, 3), dtype=np.int64)]
    per += [] if regions is None else [(cells & m).sum(axis=(2, 3), dtype=np.int64) for m in regions[1:]]
    return np.stack(per, axis=1)
