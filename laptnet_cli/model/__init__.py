"""The networks (stage 4): torch only, no file I/O.

``encoder`` (camera trunks + head), ``lift`` (feature cells -> BEV cells, spec §6), ``bev_pool``
(sum-pooling), ``decoder`` (BEV ResNet), ``laptnet`` (LAPTNet, ModelConfig, build_model) and
``lss`` (the Lift-Splat-Shoot baseline), ``pillars`` (the PointPillars pillar encoder) and
``laptnet_pp`` (LAPT-PP and the LiDAR-only PointPillars model).
"""

from laptnet_cli.model.bev_pool import POOL_METHODS, QuickCumsum, bev_sum_pool, bev_sum_pool_cumsum, splat
from laptnet_cli.model.decoder import BevDecoder
from laptnet_cli.model.encoder import (
    ENCODER_FACTORS,
    ENCODER_NAMES,
    CameraEncoder,
    ModelError,
    PretrainedReport,
    load_pretrained,
    set_stochastic_generator,
)
from laptnet_cli.model.laptnet import MODEL_NAMES, MODEL_READS, POINT_DEFAULTS, LAPTNet, ModelConfig, build_model
from laptnet_cli.model.laptnet_pp import FUSIONS, LAPTNetPP, PointPillarsNet
from laptnet_cli.model.lift import (
    DEFAULT_DEPTH_BINS,
    DEFAULT_ZBOUND,
    FRUSTUM_PIXELS,
    LiftIndex,
    depth_bin_values,
    frustum_lift_indices,
    frustum_pixels,
    lidar_lift_indices,
    num_depth_bins,
)
from laptnet_cli.model.lss import LSS
from laptnet_cli.model.pillars import PillarEncoder

__all__ = [
    "DEFAULT_DEPTH_BINS",
    "DEFAULT_ZBOUND",
    "ENCODER_FACTORS",
    "ENCODER_NAMES",
    "FRUSTUM_PIXELS",
    "FUSIONS",
    "LSS",
    "MODEL_NAMES",
    "MODEL_READS",
    "POINT_DEFAULTS",
    "POOL_METHODS",
    "BevDecoder",
    "CameraEncoder",
    "LAPTNet",
    "LAPTNetPP",
    "LiftIndex",
    "ModelConfig",
    "ModelError",
    "PillarEncoder",
    "PointPillarsNet",
    "PretrainedReport",
    "QuickCumsum",
    "bev_sum_pool",
    "bev_sum_pool_cumsum",
    "build_model",
    "depth_bin_values",
    "frustum_lift_indices",
    "frustum_pixels",
    "lidar_lift_indices",
    "load_pretrained",
    "num_depth_bins",
    "set_stochastic_generator",
    "splat",
]
