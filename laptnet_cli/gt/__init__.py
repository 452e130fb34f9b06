"""(2) ``laptnet gen-gt``: ground-truth BEV grids of box footprints and map polygons (spec §2, §3).

``raster`` (the cell-centre rule), ``targets`` (one sample's boxes and polygons in the grid
frame), ``format`` (the shards, their writer and the reader :class:`GroundTruth`, also of
predictions), ``stage`` (the command).
"""

from laptnet_cli.gt.format import GroundTruth, unpack_grids

__all__ = ["GroundTruth", "unpack_grids"]
