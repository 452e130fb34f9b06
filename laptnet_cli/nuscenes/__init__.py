"""Reading nuScenes-format folders: tables and their index, map expansion, LiDAR, splits."""

from laptnet_cli.nuscenes.lidar import lidar_sweeps, load_lidar_points
from laptnet_cli.nuscenes.maps import MapExpansion
from laptnet_cli.nuscenes.tables import Boxes, NuScenesDataset, Sample, SampleData, Scene

__all__ = [
    "Boxes", "MapExpansion", "NuScenesDataset", "Sample", "SampleData", "Scene", "lidar_sweeps", "load_lidar_points",
]
