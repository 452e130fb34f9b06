"""IoUCounts (iou.py), the one IoU accumulator: against a slow obvious loop over samples, rows,
regions and classes; numpy and torch inputs; empty unions; merge; exactness beyond float32."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from laptnet_cli.iou import IoUCounts


def _slow(pred, true, rows_of, regions):
    """The counts by the definition: a Python loop over every (sample, row, region, class)."""
    b, c, _, _ = pred.shape
    r, k = rows_of.shape[1], regions.shape[0]
    inter, union, positives = (np.zeros((r, k, c), np.int64) for _ in range(3))
    for s in range(b):
        for row in range(r):
            if not rows_of[s, row]:
                continue
            for reg in range(k):
                for j in range(c):
                    p, t, m = pred[s, j], true[s, j], regions[reg]
                    inter[row, reg, j] += int(np.count_nonzero(p & t & m))
                    union[row, reg, j] += int(np.count_nonzero((p | t) & m))
                    positives[row, reg, j] += int(np.count_nonzero(t & m))
    return inter, union, positives


def _case(seed, b=5, c=3, h=6, w=7, r=3, k=3):
    rng = np.random.default_rng(seed)
    pred, true = rng.random((b, c, h, w)) < 0.3, rng.random((b, c, h, w)) < 0.4
    pred[:, 1], true[:, 1] = False, False  # class 1: empty unions everywhere
    rows_of = (rng.random((b, r)) < 0.5).astype(np.int64)
    rows_of[:, -1] = 0  # the last row holds no sample
    regions = np.concatenate([np.ones((1, h, w), bool), rng.random((k - 1, h, w)) < 0.5])
    return pred, true, rows_of, regions


@pytest.mark.parametrize("kind", ["numpy", "torch"])
def test_counts_equal_the_slow_loop(kind):
    pred, true, rows_of, regions = _case(0)
    acc = IoUCounts(3, 3, 3)
    if kind == "torch":
        acc.add(torch.from_numpy(pred), torch.from_numpy(true), torch.from_numpy(rows_of), torch.from_numpy(regions))
    else:
        acc.add(pred, true, rows_of, regions)
    inter, union, positives = _slow(pred, true, rows_of, regions)
    assert acc.inter.dtype == np.int64 and acc.inter.shape == (3, 3, 3)
    assert (acc.inter == inter).all() and (acc.union == union).all() and (acc.positives == positives).all()
    iou = acc.iou()
    assert iou.dtype == np.float64
    assert np.isnan(iou[:, :, 1]).all() and np.isnan(iou[2]).all()  # empty class, empty row
    defined = union > 0
    assert np.array_equal(iou[defined], inter[defined] / union[defined])
    assert acc.mean_iou(0, 1) == pytest.approx(np.mean([inter[0, 1, j] / union[0, 1, j] for j in (0, 2)]))
    assert acc.mean_iou(row=2) is None


def test_defaults_are_one_row_and_the_whole_grid():
    pred, true, _, _ = _case(1)
    acc = IoUCounts(1, 1, 3)
    acc.add(pred, true)
    inter, union, positives = _slow(pred, true, np.ones((len(pred), 1), np.int64), np.ones((1, 6, 7), bool))
    assert (acc.inter == inter).all() and (acc.union == union).all() and (acc.positives == positives).all()
    with pytest.raises(ValueError, match="rows"):
        IoUCounts(2, 1, 3).add(pred, true)
    with pytest.raises(ValueError, match="regions"):
        IoUCounts(1, 2, 3).add(pred, true)


def test_merge_equals_one_accumulator_over_all_batches():
    pred, true, rows_of, regions = _case(2, b=9)
    whole = IoUCounts(3, 3, 3)
    whole.add(pred, true, rows_of, regions)
    parts = []
    for lo, hi in ((0, 4), (4, 5), (5, 9)):
        part = IoUCounts(3, 3, 3)
        part.add(pred[lo:hi], true[lo:hi], rows_of[lo:hi], regions)
        parts.append(part)
    merged = parts[0].merge(parts[1]).merge(parts[2])
    for name in ("inter", "union", "positives"):
        assert np.array_equal(getattr(merged, name), getattr(whole, name))
    assert parts[0].inter.sum() <= whole.inter.sum()  # merge made a new object
    assert whole.all_reduce() is whole  # no process group: a no-op
    assert np.array_equal(whole.inter, merged.inter)
    with pytest.raises(ValueError):
        whole.merge(IoUCounts(1, 3, 3))


def test_counts_stay_exact_beyond_float32():
    """2^24 + 1 cells: a float32 sum would round it; the counts are integers."""
    n = 2**12 + 1
    pred = np.ones((1, 1, n, 2**12), bool)
    acc = IoUCounts(1, 1, 1)
    for _ in range(2):
        acc.add(pred, pred)
    assert int(acc.inter[0, 0, 0]) == 2 * n * 2**12 and int(acc.union[0, 0, 0]) == 2 * n * 2**12


def test_bad_arguments_are_refused():
    pred, true, rows_of, regions = _case(3)
    acc = IoUCounts(3, 3, 3)
    with pytest.raises(ValueError, match="bool"):
        acc.add(pred.astype(np.uint8), true, rows_of, regions)
    with pytest.raises(ValueError, match="region 0"):
        acc.add(pred, true, rows_of, regions[::-1].copy() & False)
    with pytest.raises(ValueError, match="rows_of"):
        acc.add(pred, true, rows_of * 2, regions)
    with pytest.raises(ValueError, match="pred and true"):
        acc.add(pred[:, :2], true[:, :2], rows_of, regions)


def test_by_class_names_the_classes():
    logits = torch.full((2, 3, 4, 4), -1.0)
    target = torch.zeros((2, 3, 4, 4))
    logits[0, 0, 0, :2] = 1.0
    target[0, 0, 0, 0] = 1.0  # a: I 1, U 2
    logits[1, 0].view(-1)[:10] = 1.0
    target[1, 0].view(-1)[:9] = 1.0  # a: I 9, U 10
    target[1, 2, 3, 3] = 1.0  # c: I 0, U 1
    counts = IoUCounts(1, 1, 3)
    counts.add(logits > 0, target > 0.5)
    assert counts.by_class(("a", "b", "c")) == {"a": 10 / 12, "b": None, "c": 0.0}
    assert counts.mean_iou() == pytest.approx((10 / 12 + 0.0) / 2)
