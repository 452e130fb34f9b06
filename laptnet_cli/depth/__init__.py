"""(3) ``laptnet precompute-depth``: closest-point, min-pooled sparse depth maps per camera (spec §4)."""

from laptnet_cli.depth.stage import DepthMaps, DepthSample, LidarSettings

__all__ = ["DepthMaps", "DepthSample", "LidarSettings"]
