"""laptnet: LiDAR-aided perspective transform (LAPTNet) BEV pipeline on nuScenes-format data."""

__version__ = "0.1.0"
