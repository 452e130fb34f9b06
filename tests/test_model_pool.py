"""BEV sum-pooling (index_add_, scatter_add_, QuickCumsum) against a brute-force loop over points."""

import pytest
import torch

from laptnet_cli.model.bev_pool import POOL_METHODS, QuickCumsum, bev_sum_pool, bev_sum_pool_cumsum

DEVICES = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])


def brute_force(features, index, num_cells):
    """Loop over points: the obvious reference."""
    out = [[0.0] * features.shape[1] for _ in range(num_cells)]
    for p in range(features.shape[0]):
        for c in range(features.shape[1]):
            out[int(index[p])][c] += float(features[p, c])
    return torch.tensor(out, dtype=torch.float64)


def random_case(seed, points=300, cells=50, channels=5, device="cpu"):
    g = torch.Generator().manual_seed(seed)
    features = torch.randn(points, channels, generator=g, dtype=torch.float64)
    # Cells 0..cells-1 with repeats; a third of the cells stay empty.
    index = torch.randint(0, cells * 2 // 3, (points,), generator=g) * 3 // 2
    return features.to(device), index.to(device), cells


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("method", POOL_METHODS)
def test_values_and_gradients_match_brute_force(method, device):
    features, index, cells = random_case(0, device=device)
    assert (torch.bincount(index.cpu(), minlength=cells) == 0).any()  # empty cells are exercised
    assert torch.bincount(index.cpu()).max() > 1  # repeats too
    ref = brute_force(features.cpu(), index.cpu(), cells)

    x = features.clone().requires_grad_(True)
    out = bev_sum_pool(x, index, cells, method)
    assert out.shape == (cells, 5) and out.dtype == torch.float64
    torch.testing.assert_close(out.cpu(), ref, rtol=1e-12, atol=1e-12)

    # d(sum(out * w))/d features[p] = w[index[p]]: each point gets its cell's weight.
    w = torch.randn(cells, 5, dtype=torch.float64, generator=torch.Generator().manual_seed(1)).to(device)
    (out * w).sum().backward()
    torch.testing.assert_close(x.grad.cpu(), w.cpu()[index.cpu()], rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("device", DEVICES)
def test_cumsum_and_index_add_agree_in_float32_and_half(device):
    features, index, cells = random_case(2, points=2000, cells=400, channels=16, device=device)
    for dtype in (torch.float32, torch.bfloat16):
        x = features.to(dtype)
        a = bev_sum_pool(x, index, cells)
        b = bev_sum_pool_cumsum(x, index, cells)
        assert a.dtype == b.dtype == torch.float32  # half inputs are accumulated in float32
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-4)


def test_gradcheck_quick_cumsum():
    values = torch.randn(12, 3, dtype=torch.float64, requires_grad=True)
    run_last = torch.tensor([0, 1, 0, 0, 1, 1, 0, 0, 0, 0, 0, 1], dtype=torch.bool)
    assert torch.autograd.gradcheck(lambda v: QuickCumsum.apply(v, run_last), (values,))
    sums = QuickCumsum.apply(values, run_last)
    torch.testing.assert_close(sums[1], values[2:5].sum(0))


def test_empty_and_all_in_one_cell():
    for method in POOL_METHODS:
        x = torch.zeros(0, 4, requires_grad=True)
        out = bev_sum_pool(x, torch.zeros(0, dtype=torch.int64), 7, method)
        assert out.shape == (7, 4) and not out.any()
        out.sum().backward()
        x = torch.randn(9, 4, requires_grad=True)
        out = bev_sum_pool(x, torch.full((9,), 3), 5, method)
        torch.testing.assert_close(out[3], x.detach().sum(0))
        assert out[[0, 1, 2, 4]].abs().sum() == 0


def test_runs_under_autocast():
    """Under CPU autocast the bf16 features are summed in float32: the sums of the bf16 values by a loop,
    and each point's gradient that of its cell."""
    features, index, cells = random_case(3, channels=8)
    x = features.float().requires_grad_(True)
    half = x.detach().to(torch.bfloat16).double()  # the values the pool is given
    expected = torch.zeros(cells, 8, dtype=torch.float64)
    for p in range(len(index)):
        expected[index[p]] += half[p]
    weights = torch.randn(cells, 8, generator=torch.Generator().manual_seed(4))
    for method in POOL_METHODS:
        x.grad = None
        with torch.autocast("cpu", dtype=torch.bfloat16):
            out = bev_sum_pool(x.to(torch.bfloat16), index, cells, method)
            assert out.dtype == torch.float32
            (out * weights).sum().backward()
        torch.testing.assert_close(out.double(), expected, rtol=1e-6, atol=1e-5, msg=lambda m, k=method: f"{k}: {m}")
        # d/dx of sum(weights * out) is the weights of each point's cell, rounded to bf16 by the cast's backward
        torch.testing.assert_close(x.grad, weights[index].to(torch.bfloat16).float(), rtol=0, atol=0)


def test_bad_arguments():
    with pytest.raises(ValueError, match="method"):
        bev_sum_pool(torch.zeros(2, 1), torch.zeros(2, dtype=torch.int64), 3, "atomic")
    with pytest.raises(ValueError, match="int64"):
        bev_sum_pool(torch.zeros(2, 1), torch.zeros(2, dtype=torch.int32), 3)
    with pytest.raises(ValueError, match="bev_index"):
        bev_sum_pool(torch.zeros(2, 1), torch.zeros(3, dtype=torch.int64), 3)
