"""The LiDAR-feature models of the authors' family: LAPT-PP and the LiDAR-only PointPillars baseline.

    LAPT-PP (``laptnet-pp``), LAPTNet plus a PointPillars branch (Diaz-Zapata et al.'s LAPTNet_PP):
        images, depth ─► LAPTNet's lift + sum-pool ─► camera BEV (B, C, H, W)
        LiDAR points (grid frame) ─► pillar encoder ─► pillar BEV (B, C, H, W)
        fusion: add (the authors' default) ─► (B, C, H, W), or concat ─► (B, 2C, H, W)
        ─► BEV decoder ─► logits (B, n_classes, H, W)

    PointPillars (``pointpillars``): LiDAR points ─► pillar encoder ─► (B, C, H, W) ─► BEV decoder.
        No images are read at all: the camera-free baseline ("how much do the cameras add?").

The points are those of spec §4's sweeps moved to the grid frame by the data pipeline (§7), with
the whole-scene augmentation already applied to them (``bev_aug`` here moves only the camera lift,
as in :class:`~laptnet_cli.model.laptnet.LAPTNet`).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import torch
from torch import Tensor, nn

from laptnet_cli.conventions import FUSION_CHOICES
from laptnet_cli.model.decoder import BevDecoder
from laptnet_cli.model.encoder import ModelError
from laptnet_cli.model.pillars import PillarEncoder

#: How LAPT-PP joins the camera and pillar BEV maps before the decoder.
FUSIONS = FUSION_CHOICES


class PointPillarsNet(nn.Module):
    """forward(points (P, F) x, y, z, intensity in the grid frame (F = 4, ``xyzi``) and the sweep's time lag
    (F = 5, ``xyzit``), points_batch (P,) int64 sample of each point, batch_size B) -> logits (B, n_classes,
    H, W), float32."""

    reads = ("points",)  # what the model takes of a batch (laptnet_cli.batches.forward.forward)

    def __init__(self, *, n_classes: int, xbound: Sequence[float], ybound: Sequence[float], zbound: Sequence[float],
                 channels: int, decoder_width: int, max_points: int, point_features: str):
        """The fields of ModelConfig of the same names (its defaults; build with ``build_model``)."""
        super().__init__()
        self.pillars = PillarEncoder(channels, xbound, ybound, zbound, max_points=max_points,
                                     point_features=point_features)
        self.decoder = BevDecoder(channels, n_classes, decoder_width)

    def forward(self, points: Tensor, points_batch: Tensor, batch_size: int) -> Tensor:
        bev = self.pillars(points, points_batch, batch_size)  # (B, C, H, W)
        return self.decoder(bev).float()  # (B, n_classes, H, W)


def fuse(camera: Tensor, pillars: Tensor, fusion: str) -> Tensor:
    """(B, C, H, W) camera and pillar maps -> (B, C, H, W) for ``add``, (B, 2C, H, W) for ``concat``."""
    if fusion == "add":
        return camera + pillars.to(camera.dtype)
    return torch.cat([camera, pillars.to(camera.dtype)], dim=1)


def check_fusion(fusion: str) -> None:
    if fusion not in FUSIONS:
        raise ModelError(f"fusion: expected one of {', '.join(FUSIONS)}, got '{fusion}'")


class LAPTNetPP(nn.Module):
    """forward(images (B, N, 3, fH, fW), depth {d: (B, N, fH/d, fW/d)}, inv_intrinsics (B, N, 3, 3),
    grid_from_cam (B, N, 4, 4), bev_aug (B, 4, 4) or None, points (P, F) as PointPillarsNet's, points_batch (P,))
    -> logits (B, n_classes, H, W), float32. The camera half is :class:`LAPTNet`'s, unchanged."""

    reads = ("images", "depth", "points")

    def __init__(self, *, camera: nn.Module, n_classes: int, channels: int, decoder_width: int, max_points: int,
                 fusion: str, point_features: str):
        """``camera``: a LAPTNet; the rest: the fields of ModelConfig of the same names."""
        super().__init__()
        check_fusion(fusion)
        self.fusion = fusion
        self.camera = camera  # a LAPTNet whose own decoder is not used
        del self.camera.decoder
        self.pillars = PillarEncoder(channels, camera.xbound, camera.ybound, camera.zbound, max_points=max_points,
                                     point_features=point_features)
        self.decoder = BevDecoder(channels * (2 if fusion == "concat" else 1), n_classes, decoder_width)

    @property
    def encoder(self) -> nn.Module:
        """The camera trunk (what ``--pretrained`` loads into)."""
        return self.camera.encoder

    def forward(self, images: Tensor, depth: Mapping[int, Tensor], inv_intrinsics: Tensor, grid_from_cam: Tensor,
                bev_aug: Tensor | None = None, points: Tensor | None = None,
                points_batch: Tensor | None = None) -> Tensor:
        if points is None or points_batch is None:
            raise ValueError("laptnet-pp: points and points_batch are needed")
        camera = self.camera.camera_bev(images, depth, inv_intrinsics, grid_from_cam, bev_aug)  # (B, C, H, W)
        pillars = self.pillars(points, points_batch, camera.shape[0])  # (B, C, H, W)
        return self.decoder(fuse(camera, pillars, self.fusion)).float()  # (B, n_classes, H, W)
