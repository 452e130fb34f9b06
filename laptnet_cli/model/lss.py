"""Lift-Splat-Shoot (Philion & Fidler, 2020), the baseline: learned depth, no LiDAR.

Per feature cell the encoder predicts D depth logits and C context features; the lifted feature
of bin k is ``softmax(logits)[k] * context``, placed at depth k on the cell's ray (the frustum
lift of :mod:`laptnet_cli.model.lift`, same frames as LAPTNet) and sum-pooled into the grid,
then decoded by the same BEV decoder. Single scale (factor 16), as in the paper.

``frustum``: ``lss`` (the default of ``--model lss``) samples the rays at LSS's own pixels,
``linspace(0, fW - 1, w)`` by ``linspace(0, fH - 1, h)``, so the baseline is the published one;
``centres`` puts them through the feature-cell centres, the rays LAPTNet's LiDAR lift uses (the
same-rays comparison). ``frames="lss"`` (an imported LSS model): the reader places the cameras by
their calibration alone (:func:`laptnet_cli.frames.grid_from_cam`) and the lift bins points with
LSS's truncating index (:data:`laptnet_cli.model.lift.BINNINGS`), so the model sees LSS's geometry.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

from torch import Tensor, nn

from laptnet_cli.model.bev_pool import splat
from laptnet_cli.model.decoder import BevDecoder
from laptnet_cli.model.encoder import CameraEncoder, ModelError
from laptnet_cli.model.lift import (
    FRUSTUM_PIXELS,
    frustum_lift_indices,
    num_depth_bins,
)

FACTOR = 16


class LSS(nn.Module):
    """forward(images (B, N, 3, fH, fW), depth (ignored: LSS sees no LiDAR), inv_intrinsics
    (B, N, 3, 3), grid_from_cam (B, N, 4, 4), bev_aug (B, 4, 4) or None) -> logits (B, n_classes, H, W)."""

    reads = ("images",)  # what the model takes of a batch (laptnet_cli.batches.forward.forward)

    def __init__(
        self,
        *,
        n_classes: int,
        xbound: Sequence[float],
        ybound: Sequence[float],
        zbound: Sequence[float],
        encoder: str,
        channels: int,
        depth_bins: Sequence[float],
        decoder_width: int,
        encoder_base_width: int,
        head_channels: int | None,
        pool: str,
        frustum: str,
        trunk_style: str,
        frames: str,
    ):
        """The fields of ModelConfig of the same names (its defaults; build with ``build_model``)."""
        super().__init__()
        if frustum not in FRUSTUM_PIXELS:
            raise ModelError(f"frustum: expected one of {', '.join(FRUSTUM_PIXELS)}, got '{frustum}'")
        self.xbound, self.ybound, self.zbound = tuple(xbound), tuple(ybound), tuple(zbound)
        self.frustum = frustum
        # LSS's frames come with LSS's voxel index rule (truncation), as its released models were trained.
        self.binning = "trunc" if frames == "lss" else "floor"
        self.depth_bins = tuple(depth_bins)
        self.D, self.C, self.pool = num_depth_bins(depth_bins), channels, pool
        self.encoder = CameraEncoder(encoder, self.D + channels, (FACTOR,), encoder_base_width, head_channels,
                                     trunk_style)
        self.decoder = BevDecoder(channels, n_classes, decoder_width)

    def forward(
        self,
        images: Tensor,
        depth: Mapping[int, Tensor] | None,
        inv_intrinsics: Tensor,
        grid_from_cam: Tensor,
        bev_aug: Tensor | None = None,
    ) -> Tensor:
        B, N = images.shape[:2]
        x = self.encoder(images.flatten(0, 1))[FACTOR]  # (B*N, D+C, h, w)
        h, w = x.shape[-2:]
        prob = x[:, : self.D].softmax(1)  # (B*N, D, h, w): depth distribution per cell
        context = x[:, self.D :].permute(0, 2, 3, 1)  # (B*N, h, w, C)
        frustum = prob[..., None] * context[:, None]  # (B*N, D, h, w, C): the outer product
        lift = frustum_lift_indices(
            inv_intrinsics,
            grid_from_cam,
            FACTOR,
            (h, w),
            self.xbound,
            self.ybound,
            self.zbound,
            self.depth_bins,
            bev_aug,
            self.frustum,
            self.binning,
        )
        points = frustum.reshape(B * N * self.D * h * w, self.C)[lift.feature_index]  # (P, C)
        bev = splat(points, lift.bev_index, (B, lift.H, lift.W), self.pool)  # (B, C, H, W)
        return self.decoder(bev).float()  # (B, n_classes, H, W)
