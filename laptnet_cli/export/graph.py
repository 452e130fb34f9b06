"""The exported module: eval's forward (laptnet_cli.batches.forward.forward) of a checkpoint's model, taking
named tensors instead of a batch dict, so that the lift's index computation (spec §6) is inside the graph.

Inputs, in this order (``B`` samples, ``N`` cameras, ``P`` LiDAR points; all dynamic):

    images          float32 (B, N, 3, fH, fW)   RGB / 255, normalised by the ImageNet mean and std
    inv_intrinsics  float32 (B, N, 3, 3)        inv(K') of the preprocessed image
    grid_from_cam   float32 (B, N, 4, 4)        camera -> grid frame (spec §6)
    depth_<d>       float32 (B, N, fH/d, fW/d)  pooled LiDAR depth, 0 = none (laptnet, laptnet-pp)
    points          float32 (P, F)              x, y, z (grid frame), intensity (laptnet-pp, pointpillars);
                                                F = 4 (point_features xyzi) or 5 (xyzit: and the sweep's
                                                time lag in seconds, the devkit's; 0 for the key frame)
    points_batch    int64   (P,)                the sample of each point, in [0, B)
    samples         int64   (B,)                pointpillars only: 0..B-1; only its length B is read (a
                                                model that reads no image has no other input that says B)

Output: ``logits`` float32 (B, n_classes, H, W). A model reads only some of them (MODEL_READS); the
others are not inputs of its graph.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from laptnet_cli.batches.forward import forward as batch_forward
from laptnet_cli.model.pillars import POINT_FEATURES

OUTPUT = "logits"


def input_specs(mcfg, final_dim) -> list[dict]:
    """[{"name", "dtype", "shape"}] of a model config's graph inputs, in order; shape entries are ints
    or the names of the dynamic axes ("B", "N", "P")."""
    f_h, f_w = (int(v) for v in final_dim)
    reads, specs = mcfg.reads, []
    if "images" in reads:
        specs += [{"name": "images", "dtype": "float32", "shape": ["B", "N", 3, f_h, f_w]},
                  {"name": "inv_intrinsics", "dtype": "float32", "shape": ["B", "N", 3, 3]},
                  {"name": "grid_from_cam", "dtype": "float32", "shape": ["B", "N", 4, 4]}]
    if "depth" in reads:
        specs += [{"name": f"depth_{d}", "dtype": "float32", "shape": ["B", "N", f_h // d, f_w // d]}
                  for d in mcfg.factors]
    if "points" in reads:
        specs += [{"name": "points", "dtype": "float32", "shape": ["P", POINT_FEATURES[mcfg.point_features]]},
                  {"name": "points_batch", "dtype": "int64", "shape": ["P"]}]
    if "images" not in reads:
        specs.append({"name": "samples", "dtype": "int64", "shape": ["B"]})
    return specs


class NamedInputs(nn.Module):
    """forward(*tensors in :func:`input_specs` order) -> logits (B, n_classes, H, W), through the very
    function eval and training call (``laptnet_cli.batches.forward.forward``) on the checkpoint's own model."""

    def __init__(self, model: nn.Module, mcfg, final_dim):
        super().__init__()
        self.model = model
        self.names = tuple(spec["name"] for spec in input_specs(mcfg, final_dim))
        self.factors = tuple(mcfg.factors)

    def forward(self, *inputs: Tensor) -> Tensor:
        batch = dict(zip(self.names, inputs, strict=True))
        if "samples" in batch:  # eval gives the LiDAR-only model B as its targets' batch size
            batch["target"] = batch.pop("samples")
        return batch_forward(self.model, batch, self.factors)


def example_inputs(mcfg, final_dim, batch: int = 2, cameras: int = 6, points: int = 256,
                   seed: int = 0) -> tuple[Tensor, ...]:
    """Inputs of the right shapes and dtypes to trace with: cameras looking forward from the grid
    origin at depths in the grid, points spread over it (their values only need to keep every step
    of the graph non-empty)."""
    gen = torch.Generator().manual_seed(seed)
    f_h, f_w = (int(v) for v in final_dim)
    K = torch.tensor([[f_w / 2.0, 0.0, f_w / 2.0], [0.0, f_w / 2.0, f_h / 2.0], [0.0, 0.0, 1.0]])
    cam_to_grid = torch.tensor([[0.0, 0.0, 1.0, 0.0], [-1.0, 0.0, 0.0, 0.0], [0.0, -1.0, 0.0, 0.0],
                                [0.0, 0.0, 0.0, 1.0]])  # camera z forward = grid x
    x_lo, x_hi = float(mcfg.xbound[0]), float(mcfg.xbound[1])
    y_lo, y_hi = float(mcfg.ybound[0]), float(mcfg.ybound[1])
    z_lo, z_hi = float(mcfg.zbound[0]), float(mcfg.zbound[1])
    out = {
        "images": torch.randn((batch, cameras, 3, f_h, f_w), generator=gen),
        "inv_intrinsics": torch.linalg.inv(K).expand(batch, cameras, 3, 3).contiguous(),
        "grid_from_cam": cam_to_grid.expand(batch, cameras, 4, 4).contiguous(),
        "points_batch": torch.sort(torch.randint(0, batch, (points,), generator=gen)).values,
        "samples": torch.arange(batch),
    }
    for d in mcfg.factors:
        depth = torch.rand((batch, cameras, f_h // d, f_w // d), generator=gen) * max(x_hi, 1.0)
        out[f"depth_{d}"] = torch.where(depth > 0.2 * x_hi, depth, torch.zeros(()))
    if "points" in mcfg.reads:  # x, y, z over the grid, intensity in [0, 1), time lags in [0, 0.5) s (xyzit)
        lo = torch.tensor([x_lo, y_lo, z_lo, 0.0, 0.0])[:POINT_FEATURES[mcfg.point_features]]
        span = torch.tensor([x_hi - x_lo, y_hi - y_lo, z_hi - z_lo, 1.0, 0.5])[:len(lo)]
        out["points"] = torch.rand((points, len(lo)), generator=gen) * span + lo
    return tuple(out[spec["name"]] for spec in input_specs(mcfg, final_dim))
