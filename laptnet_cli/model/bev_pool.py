"""BEV sum-pooling: the features of the lifted points summed into their grid cells (spec §6).

Two ways to the same sums, both differentiable with respect to the features:

- :func:`bev_sum_pool` (the default): one ``index_add_`` (or ``scatter_add_``) into a zeroed grid.
  No sort; the backward of ``index_add_`` is a gather of the output gradient at each point's cell.
- :func:`bev_sum_pool_cumsum`: the "cumsum trick" of Lift-Splat-Shoot (Philion & Fidler, 2020,
  §4.2), written from its description: sort the points by cell, take a running sum over the
  points, keep the running sum at the last point of each run of equal cells and subtract the
  previous run's; the backward hands each run's gradient back to every point of the run.

``bench/bench_bev_pool.py`` measures both; ``index_add_`` wins on CPU at the LAPTNet and LSS sizes
(forward + backward, 2 cores: 8.5 vs 10.6 ms with LiDAR points, where zeroing the 200 x 200 x 64 grid
is most of the time; 24.6 vs 210 ms for the 170k LSS frustum points), needs no sort, and has no
cancellation between large running sums, so it is the default. Half-precision features (bf16 under CPU autocast, fp16 on
CUDA) are accumulated in float32: a bf16 running sum keeps 8 bits of mantissa, so a cell that
receives a few hundred LSS frustum points would lose most of them.
"""

from __future__ import annotations

import torch
from torch import Tensor

POOL_METHODS = ("index_add", "scatter_add", "cumsum")


def _accumulation_dtype(dtype: torch.dtype) -> torch.dtype:
    """float32 for half types (see the module docstring), the features' own dtype otherwise."""
    return torch.float32 if dtype in (torch.float16, torch.bfloat16) else dtype


def _check(features: Tensor, bev_index: Tensor, num_cells: int) -> None:
    if features.dim() != 2:
        raise ValueError(f"features: expected shape (P, C), got {tuple(features.shape)}")
    if bev_index.shape != features.shape[:1]:
        raise ValueError(f"bev_index: expected shape ({features.shape[0]},), got {tuple(bev_index.shape)}")
    if bev_index.dtype != torch.int64:
        raise ValueError(f"bev_index: expected int64, got {bev_index.dtype}")
    if num_cells < 0:
        raise ValueError(f"num_cells: expected >= 0, got {num_cells}")


def bev_sum_pool(features: Tensor, bev_index: Tensor, num_cells: int, method: str = "index_add") -> Tensor:
    """Sum point features into cells: ``out[k] = sum of features[p] over p with bev_index[p] == k``.

    features (P, C), bev_index (P,) int64 in [0, num_cells) -> (num_cells, C), float32 for half
    inputs, else the features' dtype. ``method`` is ``index_add`` (default), ``scatter_add`` or
    ``cumsum`` (:func:`bev_sum_pool_cumsum`). Runs outside autocast so that the accumulation
    dtype is ours, not autocast's.
    """
    _check(features, bev_index, num_cells)
    if method == "cumsum":
        return bev_sum_pool_cumsum(features, bev_index, num_cells)
    if method not in POOL_METHODS:
        raise ValueError(f"method: expected one of {', '.join(POOL_METHODS)}, got '{method}'")
    with torch.autocast(features.device.type, enabled=False):
        values = features.to(_accumulation_dtype(features.dtype))  # (P, C)
        out = values.new_zeros((num_cells, values.shape[1]))  # (num_cells, C)
        if method == "index_add":
            return out.index_add_(0, bev_index, values)
        return out.scatter_add_(0, bev_index[:, None].expand_as(values), values)


class QuickCumsum(torch.autograd.Function):
    """Per-run sums of points already sorted by cell (the LSS cumsum trick).

    forward(values (P, C) sorted by cell, run_last (P,) bool: True at the last point of each run)
    -> (R, C), one row per run. The running sum turns "sum of a run" into "difference of two
    running sums", a single pass without atomics; the price is a sort before it and float
    cancellation between large running sums (hence float32 or wider).
    """

    @staticmethod
    def forward(ctx, values: Tensor, run_last: Tensor) -> Tensor:
        running = values.cumsum(0)  # (P, C)
        at_last = running[run_last]  # (R, C): running sum up to the end of each run
        sums = torch.cat([at_last[:1], at_last[1:] - at_last[:-1]])  # (R, C)
        # Run id of every point: the number of runs that ended strictly before it.
        run_id = torch.cumsum(run_last, 0) - run_last.long()  # (P,)
        ctx.save_for_backward(run_id)
        return sums

    @staticmethod
    def backward(ctx, grad_sums: Tensor):
        (run_id,) = ctx.saved_tensors
        return grad_sums[run_id], None  # (P, C): each point gets its run's gradient


def bev_sum_pool_cumsum(features: Tensor, bev_index: Tensor, num_cells: int) -> Tensor:
    """:func:`bev_sum_pool` through :class:`QuickCumsum`: sort by cell, run sums, place the runs.

    features (P, C), bev_index (P,) int64 -> (num_cells, C). Same values and gradients as
    ``index_add_`` up to float rounding.
    """
    _check(features, bev_index, num_cells)
    with torch.autocast(features.device.type, enabled=False):
        values = features.to(_accumulation_dtype(features.dtype))  # (P, C)
        out = values.new_zeros((num_cells, values.shape[1]))  # (num_cells, C)
        if values.shape[0] == 0:
            return out + values.sum() * 0  # keep the (empty) graph connected to the features
        order = torch.argsort(bev_index)  # (P,)
        ranks = bev_index[order]  # (P,) non-decreasing
        run_last = torch.ones_like(ranks, dtype=torch.bool)  # (P,)
        run_last[:-1] = ranks[1:] != ranks[:-1]
        sums = QuickCumsum.apply(values[order], run_last)  # (R, C)
        # Each cell is one run, so this is a plain (non-accumulating) placement.
        return out.index_copy_(0, ranks[run_last], sums)  # (num_cells, C)


def splat(values: Tensor, bev_index: Tensor, grid: tuple[int, int, int], method: str = "index_add") -> Tensor:
    """Sum lifted point features into the BEV grid: values (P, C), bev_index (P,) flat
    ``b*H*W + i*W + j``, grid (B, H, W) -> (B, C, H, W).

    The result is the channels_last-strided view of the (B*H*W, C) sums: no copy, and a decoder
    reads it as channels_last activations (see bench/bench_model.py for what that buys).
    """
    B, H, W = grid
    pooled = bev_sum_pool(values, bev_index, B * H * W, method)  # (B*H*W, C)
    return pooled.view(B, H, W, -1).permute(0, 3, 1, 2)  # (B, C, H, W)
