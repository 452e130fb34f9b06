"""One sample as a model sees it, read from the stage outputs (:class:`SampleReader`), and the
evaluation samples of a split (:class:`EvalSamples`).

One sample gives (N = 6 cameras, d a downsample factor, n the classes):

    images         uint8   (N, 3, fH, fW)   preprocessed exactly as the depth maps were (spec §4)
    depth_<d>      float32 (N, fH/d, fW/d)  pooled closest-point depth, 0 where no point (spec §4)
    inv_intrinsics float32 (N, 3, 3)        inv(K') of the preprocessed image
    grid_from_cam  float32 (N, 4, 4)        camera -> grid frame (spec §6), composed in float64
    points         float32 (P, F)           LiDAR x, y, z (grid frame), intensity (spec §7; point models);
                                            F = 4 (xyzi) or 5 (xyzit: and the sweep's time lag, s)
    target         float32 (n, H, W)        ground truth in the grid frame (spec §3)

A reader reads only what its model takes (``reads``, laptnet_cli.model.MODEL_READS): the LiDAR-only
model reads no image, no camera geometry and no depth map; LSS no depth map.

The 4x4 transforms are composed in float64 from the dataset's tables and only then rounded to
float32, so the model applies a matrix whose translation is tens of metres, never thousands.
Images stay uint8 until they reach the device (4x less to copy from loader workers); see
:func:`laptnet_cli.batches.collate.normalise_images`.

Augmentations (training only, spec §6) keep the precomputed depth valid: a horizontal image flip
mirrors the image, its depth maps and K' together (each feature cell keeps its 3D point), and a
BEV rotation about z and flip of y is applied to ``grid_from_cam`` and to the ground-truth grid
together, and to the LiDAR points. Every random draw comes from a generator seeded by (seed, epoch, position in the
epoch), so the data of a step does not depend on the number of loader workers or on a resume;
the torch generators of the training loop are seeded by
:func:`laptnet_cli.batches.order.torch_seed` of (seed, step).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from laptnet_cli.batches.augment import Augment, bev_augmentation, image_flip_matrix, warp_grid
from laptnet_cli.errors import LaptnetError
from laptnet_cli.nuscenes.images import load_image


# --- one sample ---------------------------------------------------------------------------------------
class SampleReader:
    """Builds the model inputs of one sample from the dataset index, the GT and the depth folders.

    Picklable and lazy: DataLoader workers inherit it through fork (the dataset index is shared
    copy-on-write) and each opens its own GT/depth readers on first use, which then keep one shard
    in memory at a time (samples are visited shard by shard, see :class:`EpochOrder`).
    """

    def __init__(self, dataset, gt_dir, depth_dir, classes, factors, preprocessing, grid, cameras=None,
                 reads=("images", "depth"), lidar=None, zbound=None, image_cache: int = 0, frames: str = "laptnet",
                 visibility: bool = False, blank_cameras=()):
        """``reads``: what the model takes (images, depth, points); ``lidar``: the point models'
        settings ({"nsweeps", "min_distance", "point_features", ...}, ModelConfig.lidar; no point_features:
        xyzi) with ``zbound`` the model's;
        ``frames``: how cameras are placed in the grid (frames.grid_from_cam; an LSS model's ModelConfig.frames);
        ``image_cache``: bytes of decoded images to keep in memory (:class:`ImageCache`; 0: none).
        ``visibility``: each sample also gives ``visibility`` uint8 (n, H, W), the GT's visibility levels
        (spec §3; 0 for map classes), for eval's ``--min-visibility`` mask. ``blank_cameras``: cameras
        read as if they had failed (eval's ``--drop-cameras``): their images black (uint8 0, which
        normalises to -mean/std) and their depth maps 0 (no LiDAR depth: the lift drops every cell of
        them); camera geometry and LiDAR points are untouched."""
        from laptnet_cli.batches.image_cache import ImageCache
        from laptnet_cli.conventions import CAMERA_CHANNELS, DEFAULT_ZBOUND

        self.dataset = dataset
        self.reads = tuple(reads)
        self.gt_dir = Path(gt_dir)
        self.depth_dir = Path(depth_dir) if depth_dir is not None and "depth" in self.reads else None
        self.classes = tuple(classes)
        self.factors = tuple(factors) if "depth" in self.reads else ()
        self.preprocessing = preprocessing
        self.grid = grid
        self.cameras = tuple(CAMERA_CHANNELS if cameras is None else cameras)
        if "points" in self.reads and lidar is None:
            raise ValueError("SampleReader: a model that reads points needs its lidar settings")
        self.lidar = dict(lidar) if lidar is not None else None
        self.zbound = tuple(zbound if zbound is not None else DEFAULT_ZBOUND)
        self.images = ImageCache(image_cache) if image_cache > 0 and "images" in self.reads else None
        self.frames = frames
        self.visibility = bool(visibility)
        unknown = [c for c in blank_cameras if c not in self.cameras]
        if unknown:
            raise ValueError(f"SampleReader: blank_cameras {unknown} are not among {self.cameras}")
        self.blank = np.array([c in blank_cameras for c in self.cameras], bool)  # (N,)
        self._gt = self._depth = None
        self._frames = {}  # token -> (K', grid_from_cam), read-only float64: see geometry()

    def _readers(self):
        if self._gt is None:  # opened per process; the parent verified the checksums already
            from laptnet_cli.depth.format import DepthMaps
            from laptnet_cli.gt.format import GroundTruth

            self._gt = GroundTruth.open(self.gt_dir, verify=False)
            if self.depth_dir is not None:
                self._depth = DepthMaps.open(
                    self.depth_dir, preprocessing=self.preprocessing, factors=self.factors, verify=False
                )
        return self._gt, self._depth

    def __getstate__(self):
        state = dict(self.__dict__)
        state["_gt"] = state["_depth"] = None  # readers hold open shards: each process opens its own
        state["_frames"] = {}  # and fills its own
        return state

    def points(self, token: str, bev_aug: np.ndarray | None = None) -> np.ndarray:
        """(P, F) float32: the sample's LiDAR points as the model sees them (:func:`~laptnet_cli.batches.points.
        grid_points` with this reader's lidar settings and zbound; ``bev_aug`` the whole-scene augmentation)."""
        from laptnet_cli.batches.points import grid_points

        return grid_points(self.dataset, token, self.lidar["nsweeps"], self.lidar["min_distance"], self.grid,
                           self.zbound, bev_aug, self.lidar.get("point_features", "xyzi"))

    def detached(self) -> SampleReader:
        """A copy with its own GT/depth readers and no image cache, for a few reads on the side (the
        --tensorboard pictures) that leave this reader's shard and cache as they were."""
        import copy

        other = copy.copy(self)
        other._gt = other._depth = other.images = None
        other._frames = {}
        return other

    def geometry(self, token: str) -> tuple:
        """K' (N, 3, 3) and grid_from_cam (N, 4, 4), both float64 and read-only, and the depth maps
        {d: float32 (N, fH/d, fW/d)} of a sample.

        The two matrices are functions of the sample alone (its calibrations and poses), so each is
        composed once per process and kept (about 1.2 KB a sample; 34 MB for nuScenes' 28k training
        samples): composing them took half of the reading of a sample from the image cache (two
        dozen 4 x 4 products and quaternion rotations in Python, every epoch). The kept arrays are
        the ones a fresh composition gives (the same code), so nothing depends on the cache. A
        sample whose geometry fails (LaptnetError) is not kept."""
        _, depth = self._readers()
        frames = self._frames.get(token)
        if frames is None:
            from laptnet_cli.frames import camera_geometry, grid_from_cam

            sample = self.dataset.sample(token)
            _, intrinsics = camera_geometry(self.dataset, sample, self.preprocessing, self.cameras)
            frames = (intrinsics, grid_from_cam(self.dataset, sample, self.cameras, self.frames))
            for m in frames:
                m.flags.writeable = False
            self._frames[token] = frames
        maps = depth.get(token).maps if depth is not None else {}
        return (*frames, maps)

    def lift_inputs(self, token: str, rng: np.random.Generator | None = None, augment: Augment | None = None):
        """What the lift takes, exactly as the model gets it (float32, after any augmentation):
        ``({inv_intrinsics, grid_from_cam, depth_<d>}, flip_image, bev_aug or None)``.
        Training and ``laptnet coverage`` both build their lift inputs here. A reader of points
        alone returns no lift inputs (``{}``), only the draws."""
        flip_image, aug = False, None
        if rng is not None and augment is not None and augment.enabled:  # the same draws whatever is read
            flip_image = bool(rng.random() < augment.image_flip)
            angle = rng.uniform(-augment.bev_rotation, augment.bev_rotation) if augment.bev_rotation else 0.0
            flip_y = bool(rng.random() < augment.bev_flip)
            if angle or flip_y:
                aug = bev_augmentation(angle, flip_y)
        if "images" not in self.reads and "depth" not in self.reads:
            return {}, False, aug
        intrinsics, to_grid, maps = self.geometry(token)
        if flip_image:
            maps = {d: m[:, :, ::-1] for d, m in maps.items()}
            intrinsics = image_flip_matrix(self.preprocessing.final_dim) @ intrinsics
        if aug is not None:
            to_grid = aug @ to_grid
        out = {
            "inv_intrinsics": np.linalg.inv(intrinsics).astype(np.float32),  # (N, 3, 3)
            "grid_from_cam": to_grid.astype(np.float32),  # (N, 4, 4)
        }
        for d in self.factors:
            out[f"depth_{d}"] = np.ascontiguousarray(maps[d], dtype=np.float32)  # (N, fH/d, fW/d)
            out[f"depth_{d}"][self.blank] = 0.0  # a failed camera: no LiDAR depth in its image
        return out, flip_image, aug

    def read(self, token: str, rng: np.random.Generator | None = None, augment: Augment | None = None) -> dict:
        """The numpy arrays of one sample (see the module docstring), augmented when ``rng`` is given."""
        gt, _ = self._readers()
        out, flip_image, aug = self.lift_inputs(token, rng, augment)
        if "images" in self.reads:
            fh, fw = self.preprocessing.final_dim
            black = np.zeros((3, fh, fw), np.uint8)  # a failed camera: a black frame
            step = -1 if flip_image else 1
            # one copy: the (flipped) views of the (3, fH, fW) images stacked
            out["images"] = np.stack([black if blank else self._image(self.dataset.channel_data(token, cam).filename)
                                      [:, :, ::step] for cam, blank in zip(self.cameras, self.blank, strict=True)])
            # (N, 3, fH, fW) uint8
        if "points" in self.reads:
            out["points"] = self.points(token, aug)  # (P, F) float32
        grids = gt.grids(token)
        target = np.stack([grids[name] for name in self.classes]).astype(np.float32)  # (n, H, W)
        if aug is not None:
            target = warp_grid(target, aug, self.grid)
        out["target"] = np.ascontiguousarray(target)  # (n, H, W)
        if self.visibility:
            if aug is not None:
                raise ValueError("SampleReader: visibility levels are read for evaluation, without augmentation")
            levels = gt.visibility(token)
            zeros = np.zeros((self.grid.H, self.grid.W), np.uint8)
            out["visibility"] = np.stack([levels.get(name, zeros) for name in self.classes])  # (n, H, W) uint8
        return out

    def _image(self, filename: str) -> np.ndarray:
        """One camera image, preprocessed, channels first (3, fH, fW) uint8: decoded, or from the image
        cache (kept channels first, so a cached read copies it once, into the sample's stack)."""
        def load():
            return np.ascontiguousarray(load_image(self.dataset.dataroot / filename, self.preprocessing)
                                        .transpose(2, 0, 1))

        return self.images.get(filename, load) if self.images is not None else load()

    @classmethod
    def for_model(cls, mcfg, dataset, gt_dir, depth_dir, classes, preprocessing, grid,
                  image_cache: int = 0, visibility: bool = False, blank_cameras=()) -> SampleReader:
        """The reader of what a model (its ModelConfig) takes: its reads, depth factors, LiDAR settings."""
        return cls(dataset, gt_dir, depth_dir, classes, mcfg.factors, preprocessing, grid, reads=mcfg.reads,
                   lidar=mcfg.lidar, zbound=mcfg.zbound, image_cache=image_cache, frames=mcfg.frames or "laptnet",
                   visibility=visibility, blank_cameras=blank_cameras)




class EvalSamples:
    """A map-style torch dataset of single samples in a fixed order, unaugmented (validation, eval).

    A sample that cannot be read gives ``{"error": message}`` (``on_error="stop"``) or, with
    ``"skip"``, ``{"skipped": reason}``; :func:`collate_eval` sorts them out of the batch.
    """

    def __init__(self, reader: SampleReader, tokens: list, on_error: str = "stop"):
        self.reader, self.tokens, self.on_error = reader, list(tokens), on_error

    def __len__(self) -> int:
        return len(self.tokens)

    def __getitem__(self, k: int) -> dict:
        try:
            item = self.reader.read(self.tokens[k])
        except LaptnetError as exc:
            key = "skipped" if self.on_error == "skip" else "error"
            return {key: str(exc), "sample_token": self.tokens[k], "index": k}
        item["index"] = np.int64(k)
        return item


