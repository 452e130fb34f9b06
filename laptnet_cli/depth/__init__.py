"""(3) ``laptnet precompute-depth``: closest-point, min-pooled sparse depth maps per camera (spec §4).

``pooling`` (the numeric core), ``sample`` (one sample of a dataset), ``format`` (the shards and
their reader :class:`DepthMaps`), ``stage`` (the command).
"""

from laptnet_cli.depth.format import DepthMaps, DepthSample
from laptnet_cli.depth.sample import LidarSettings

__all__ = ["DepthMaps", "DepthSample", "LidarSettings"]
