"""Training and evaluation batches: what the model needs of one sample, read from the stage outputs.

One sample gives (N = 6 cameras, d a downsample factor, n the classes):

    images         uint8   (N, 3, fH, fW)   preprocessed exactly as the depth maps were (spec §4)
    depth_<d>      float32 (N, fH/d, fW/d)  pooled closest-point depth, 0 where no point (spec §4)
    inv_intrinsics float32 (N, 3, 3)        inv(K') of the preprocessed image
    grid_from_cam  float32 (N, 4, 4)        camera -> grid frame (spec §6), composed in float64
    target         float32 (n, H, W)        ground truth in the grid frame (spec §3)

The 4x4 transforms are composed in float64 from the dataset's tables and only then rounded to
float32, so the model applies a matrix whose translation is tens of metres, never thousands.
Images stay uint8 until they reach the device (4x less to copy from loader workers); see
:func:`normalise_images`.

Augmentations (training only, spec §6) keep the precomputed depth valid: a horizontal image flip
mirrors the image, its depth maps and K' together (each feature cell keeps its 3D point), and a
BEV rotation about z and flip of y is applied to ``grid_from_cam`` and to the ground-truth grid
together. Every random draw comes from a generator seeded by (seed, epoch, position in the
epoch), so the data of a step does not depend on the number of loader workers or on a resume;
the torch generators of the training loop are seeded by :func:`torch_seed` of (seed, step).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from laptnet_cli.errors import LaptnetError

#: ImageNet statistics, what ImageNet-pretrained trunks expect (RGB order).
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


@dataclass(frozen=True)
class Augment:
    """Augmentation settings; ``Augment.off()`` for validation and evaluation."""

    image_flip: float = 0.5  # probability of a horizontal flip of all six images
    bev_rotation: float = 22.5  # degrees: rotation about z drawn from U(-a, a)
    bev_flip: float = 0.5  # probability of mirroring y (left <-> right)

    @classmethod
    def off(cls) -> Augment:
        return cls(0.0, 0.0, 0.0)

    @property
    def enabled(self) -> bool:
        return bool(self.image_flip or self.bev_rotation or self.bev_flip)


# --- images -----------------------------------------------------------------------------------------
def reduced_decode_factor(preprocessing) -> int:
    """The largest k in (8, 4, 2, 1) with resize * k <= 1: decode the JPEG at 1/k, then shrink.

    libjpeg's scaled decode (``cv2.IMREAD_REDUCED_COLOR_k``) maps the image onto a k times
    smaller one with the same continuous pixel geometry, so the remaining resize by ``r * k`` lands
    every pixel where a full decode resized by ``r`` would: K' is unchanged. It is several times
    faster than decoding 1600 x 900 pixels to throw most away. Needs image sides divisible by k.
    """
    width, height = preprocessing.image_size
    for k in (8, 4, 2):
        if preprocessing.resize * k <= 1.0 and width % k == 0 and height % k == 0:
            return k
    return 1


_REDUCED_FLAGS = {1: None, 2: "IMREAD_REDUCED_COLOR_2", 4: "IMREAD_REDUCED_COLOR_4", 8: "IMREAD_REDUCED_COLOR_8"}


def read_image(path, flag=None) -> np.ndarray:
    """BGR uint8 (H, W, 3) of the image file at ``path`` (``flag``: a ``cv2.IMREAD_*`` flag, colour by
    default, always with ``IMREAD_IGNORE_ORIENTATION``: the stored pixels, whatever the EXIF
    Orientation tag says); LaptnetError naming the file when it is missing, truncated or not decodable.

    Why not ``cv2.imread`` alone: libjpeg decodes a truncated JPEG "successfully", greying out the
    missing rows with only a warning on stderr. A JPEG must end with its end-of-image marker.
    """
    import cv2

    path = Path(path)
    try:
        data = np.fromfile(path, dtype=np.uint8)
    except FileNotFoundError:
        raise LaptnetError(f"{path}: image file missing") from None
    except OSError as exc:
        raise LaptnetError(f"{path}: cannot read ({exc.strerror or exc})") from None
    if not len(data):
        raise LaptnetError(f"{path}: empty image file (0 bytes)")
    if data[:2].tobytes() == b"\xff\xd8" and not data[-64:].tobytes().rstrip(b"\x00\r\n\t ").endswith(b"\xff\xd9"):
        raise LaptnetError(f"{path}: truncated JPEG (no end-of-image marker)")
    # The stored pixels, as PIL and the devkit read them: never rotated by an EXIF Orientation tag.
    image = cv2.imdecode(data, (cv2.IMREAD_COLOR if flag is None else flag) | cv2.IMREAD_IGNORE_ORIENTATION)
    if image is None:
        raise LaptnetError(f"{path}: not a readable image (corrupt?)")
    return image


def load_image(path, preprocessing, factor: int | None = None) -> np.ndarray:
    """RGB uint8 (fH, fW, 3): the JPEG at ``path`` decoded (at 1/k when it can) then resized and
    cropped as ``preprocessing`` says. LaptnetError naming the file when it cannot be decoded."""
    import cv2

    k = reduced_decode_factor(preprocessing) if factor is None else factor
    flag = cv2.IMREAD_COLOR if k == 1 else getattr(cv2, _REDUCED_FLAGS[k])
    image = read_image(path, flag)
    width, height = preprocessing.image_size
    if (image.shape[1], image.shape[0]) != (width // k, height // k):
        raise LaptnetError(
            f"{path}: image is {image.shape[1] * k} x {image.shape[0] * k} but the depth maps were made for "
            f"{width} x {height}"
        )
    resized = cv2.resize(image, preprocessing.resized_size, interpolation=cv2.INTER_AREA)
    return np.ascontiguousarray(preprocessing.crop_resized(resized)[:, :, ::-1])  # BGR -> RGB


def normalise_images(images):
    """uint8 (..., 3, fH, fW) on any device -> float32 normalised by the ImageNet mean and std."""
    import torch

    mean = torch.tensor(IMAGENET_MEAN, device=images.device).view(3, 1, 1)
    std = torch.tensor(IMAGENET_STD, device=images.device).view(3, 1, 1)
    return (images.float() / 255.0 - mean) / std


# --- augmentation geometry -------------------------------------------------------------------------
def image_flip_matrix(final_dim) -> np.ndarray:
    """F with ``K'_flipped = F K'``: u -> fW - u (pixel column c -> fW - 1 - c), v unchanged."""
    return np.array([[-1.0, 0.0, final_dim[1]], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])


def bev_augmentation(angle_degrees: float, flip_y: bool) -> np.ndarray:
    """4x4 ``A`` applied to grid-frame points, ``p' = A p``: mirror y (when asked), then rotate about z."""
    a = math.radians(angle_degrees)
    rot = np.eye(4)
    rot[:2, :2] = [[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]]
    flip = np.diag([1.0, -1.0 if flip_y else 1.0, 1.0, 1.0])
    return rot @ flip


def warp_grid(grids: np.ndarray, aug: np.ndarray, grid) -> np.ndarray:
    """Ground truth under the BEV augmentation: cell (i, j) of the result takes the source cell that
    contains ``inv(A)`` of its centre (0 outside the grid). (n, H, W) -> (n, H, W), same dtype.

    For a y-flip of a grid symmetric in y this is the exact mirror ``grids[:, :, ::-1]``; for a
    rotation it is the nearest-cell resampling of the cell-centre rule.
    """
    (xmin, _, dx), (ymin, _, dy) = grid.xbound, grid.ybound
    h, w = grids.shape[-2:]
    x = xmin + (np.arange(h) + 0.5) * dx
    y = ymin + (np.arange(w) + 0.5) * dy
    xx, yy = np.meshgrid(x, y, indexing="ij")  # (H, W) centres
    inv = np.linalg.inv(aug)
    sx = inv[0, 0] * xx + inv[0, 1] * yy + inv[0, 3]
    sy = inv[1, 0] * xx + inv[1, 1] * yy + inv[1, 3]
    si = np.floor((sx - xmin) / dx).astype(np.int64)
    sj = np.floor((sy - ymin) / dy).astype(np.int64)
    inside = (si >= 0) & (si < h) & (sj >= 0) & (sj < w)
    out = np.zeros_like(grids)
    out[:, inside] = grids[:, si[inside], sj[inside]]
    return out


# --- one sample ---------------------------------------------------------------------------------------
class SampleReader:
    """Builds the model inputs of one sample from the dataset index, the GT and the depth folders.

    Picklable and lazy: DataLoader workers inherit it through fork (the dataset index is shared
    copy-on-write) and each opens its own GT/depth readers on first use, which then keep one shard
    in memory at a time (samples are visited shard by shard, see :class:`EpochOrder`).
    """

    def __init__(self, dataset, gt_dir, depth_dir, classes, factors, preprocessing, grid, cameras=None):
        from laptnet_cli.conventions import CAMERA_CHANNELS

        self.dataset = dataset
        self.gt_dir, self.depth_dir = Path(gt_dir), Path(depth_dir)
        self.classes = tuple(classes)
        self.factors = tuple(factors)
        self.preprocessing = preprocessing
        self.grid = grid
        self.cameras = tuple(CAMERA_CHANNELS if cameras is None else cameras)
        self._gt = self._depth = None

    def _readers(self):
        if self._gt is None:  # opened per process; the parent verified the checksums already
            from laptnet_cli.depth.format import DepthMaps
            from laptnet_cli.gt.format import GroundTruth

            self._gt = GroundTruth.open(self.gt_dir, verify=False)
            self._depth = DepthMaps.open(
                self.depth_dir, preprocessing=self.preprocessing, factors=self.factors, verify=False
            )
        return self._gt, self._depth

    def __getstate__(self):
        state = dict(self.__dict__)
        state["_gt"] = state["_depth"] = None  # readers hold open shards: each process opens its own
        return state

    def geometry(self, token: str) -> tuple:
        """K' (N, 3, 3) and grid_from_cam (N, 4, 4), both float64, and the depth maps
        {d: float32 (N, fH/d, fW/d)} of a sample."""
        from laptnet_cli.frames import camera_geometry, grid_from_cam

        _, depth = self._readers()
        sample = self.dataset.sample(token)
        _, intrinsics = camera_geometry(self.dataset, sample, self.preprocessing, self.cameras)
        return intrinsics, grid_from_cam(self.dataset, sample, self.cameras), depth.get(token).maps

    def lift_inputs(self, token: str, rng: np.random.Generator | None = None, augment: Augment | None = None):
        """What the lift takes, exactly as the model gets it (float32, after any augmentation):
        ``({inv_intrinsics, grid_from_cam, depth_<d>}, flip_image, bev_aug or None)``.
        Training and ``laptnet coverage`` both build their lift inputs here."""
        intrinsics, to_grid, maps = self.geometry(token)
        flip_image, aug = False, None
        if rng is not None and augment is not None and augment.enabled:
            flip_image = bool(rng.random() < augment.image_flip)
            angle = rng.uniform(-augment.bev_rotation, augment.bev_rotation) if augment.bev_rotation else 0.0
            flip_y = bool(rng.random() < augment.bev_flip)
            if flip_image:
                maps = {d: m[:, :, ::-1] for d, m in maps.items()}
                intrinsics = image_flip_matrix(self.preprocessing.final_dim) @ intrinsics
            if angle or flip_y:
                aug = bev_augmentation(angle, flip_y)
                to_grid = aug @ to_grid
        out = {
            "inv_intrinsics": np.linalg.inv(intrinsics).astype(np.float32),  # (N, 3, 3)
            "grid_from_cam": to_grid.astype(np.float32),  # (N, 4, 4)
        }
        for d in self.factors:
            out[f"depth_{d}"] = np.ascontiguousarray(maps[d], dtype=np.float32)  # (N, fH/d, fW/d)
        return out, flip_image, aug

    def read(self, token: str, rng: np.random.Generator | None = None, augment: Augment | None = None) -> dict:
        """The numpy arrays of one sample (see the module docstring), augmented when ``rng`` is given."""
        gt, _ = self._readers()
        out, flip_image, aug = self.lift_inputs(token, rng, augment)
        images = np.stack(
            [
                load_image(self.dataset.dataroot / self.dataset.channel_data(token, cam).filename, self.preprocessing)
                for cam in self.cameras
            ]
        )  # (N, fH, fW, 3) uint8
        if flip_image:
            images = images[:, :, ::-1]
        grids = gt.grids(token)
        target = np.stack([grids[name] for name in self.classes]).astype(np.float32)  # (n, H, W)
        if aug is not None:
            target = warp_grid(target, aug, self.grid)
        out["images"] = np.ascontiguousarray(images.transpose(0, 3, 1, 2))  # (N, 3, fH, fW) uint8
        out["target"] = np.ascontiguousarray(target)  # (n, H, W)
        return out


# --- the order of samples ---------------------------------------------------------------------------
class EpochOrder:
    """The sample order of every epoch, a pure function of (seed, epoch): resumable exactly.

    Shards are shuffled, then samples within each shard, so readers keep one shard in memory.
    Each epoch is padded (by wrapping around) to a whole number of ``world * batch_size``, so all
    ranks run the same number of steps; rank r takes every world-th batch of the padded order.
    """

    def __init__(self, shard_of: list, seed: int, batch_size: int, world: int = 1, shuffle: bool = True):
        if not shard_of:
            raise LaptnetError("no samples to train on")
        self.shard_of = np.asarray(shard_of)
        self.seed, self.batch_size, self.world, self.shuffle = int(seed), int(batch_size), int(world), shuffle
        per_step = self.batch_size * self.world
        self.steps_per_epoch = max(1, math.ceil(len(self.shard_of) / per_step))

    def epoch(self, epoch: int) -> np.ndarray:
        """Indices (steps_per_epoch * world * batch_size,) of one epoch, all ranks together."""
        n = len(self.shard_of)
        if self.shuffle:
            rng = np.random.default_rng([self.seed, epoch, 0x5EED])
            shards = np.unique(self.shard_of)
            order = np.concatenate(
                [rng.permutation(np.flatnonzero(self.shard_of == s)) for s in rng.permutation(shards)]
            )
        else:
            order = np.arange(n)
        total = self.steps_per_epoch * self.batch_size * self.world
        return np.resize(order, total)  # wraps around to pad

    def batch(self, epoch: int, step_in_epoch: int, rank: int = 0) -> np.ndarray:
        """The sample indices of one rank's batch."""
        order = self.epoch(epoch).reshape(self.steps_per_epoch, self.world, self.batch_size)
        return order[step_in_epoch, rank]


def sample_rng(seed: int, epoch: int, position: int) -> np.random.Generator:
    """The augmentation generator of one sample of one epoch (independent of workers and resumes)."""
    return np.random.default_rng([int(seed), int(epoch), int(position)])


#: The streams of :func:`torch_seed`: what a torch.Generator seeded with it draws.
STOCHASTIC_DEPTH_STREAM, TRAIN_LOADER_STREAM, VAL_LOADER_STREAM = 0x5D, 0x71, 0x7A


def torch_seed(seed: int, step: int, rank: int, stream: int) -> int:
    """A seed (63 bits) for a torch.Generator, a pure function of (seed, step, rank, stream).

    The training loop seeds the model's stochastic-depth generator with it before every step and
    the DataLoaders' own generators (what an iterator draws its workers' base seed from) with the
    step it starts at, so no draw depends on torch's global generator, on a resume or on the
    number of loader workers. (The loading code itself draws only from :func:`sample_rng`.)
    """
    state = np.random.SeedSequence([int(seed), int(step), int(rank), int(stream)]).generate_state(1, np.uint64)
    return int(state[0] >> np.uint64(1))


class TrainBatches:
    """A map-style torch dataset over steps: item k is the batch of step ``start + k`` of this rank.

    Batching here (not in the DataLoader) keeps the step -> samples map explicit, so a resumed run
    feeds the exact batches an uninterrupted run would.

    A sample that cannot be read (a corrupt JPEG) stops the run (``on_error="stop"``: the item is
    ``{"error": message}``, raised by the training loop, so a loader worker's error is one line and
    not a wrapped traceback) or, with ``on_error="skip"``, is replaced by the next sample of the
    epoch order with the same augmentation draw: a function of (seed, epoch, position) still, so a
    resumed run stays exact. The item then lists what it skipped under ``"skipped"`` (JSON text).
    """

    def __init__(
        self,
        reader: SampleReader,
        tokens: list,
        order: EpochOrder,
        start_step: int,
        steps: int,
        augment: Augment,
        rank: int = 0,
        on_error: str = "stop",
    ):
        self.reader, self.tokens, self.order = reader, list(tokens), order
        self.start_step, self.steps, self.augment, self.rank = int(start_step), int(steps), augment, int(rank)
        self.on_error = on_error

    def __len__(self) -> int:
        return max(0, self.steps - self.start_step)

    def __getitem__(self, k: int) -> dict:
        step = self.start_step + k
        epoch, in_epoch = divmod(step, self.order.steps_per_epoch)
        indices = self.order.batch(epoch, in_epoch, self.rank)
        base = (in_epoch * self.order.world + self.rank) * self.order.batch_size
        samples, skipped = [], []
        try:
            for b, i in enumerate(indices):
                if self.on_error == "skip":
                    samples.append(self._read_or_next(epoch, base + b, skipped))
                else:
                    samples.append(self.reader.read(self.tokens[i], sample_rng(self.order.seed, epoch, base + b),
                                                    self.augment))
        except LaptnetError as exc:
            return {"error": str(exc)}
        batch = collate(samples)
        if skipped:
            import json

            batch["skipped"] = json.dumps(skipped)
        return batch

    def _read_or_next(self, epoch: int, position: int, skipped: list) -> dict:
        """The sample at ``position`` of the epoch order or, when it fails to load, the first after
        it that loads (wrapping around); the augmentation draw stays that of ``position``."""
        order = self.order.epoch(epoch)
        last = None
        for offset in range(len(order)):
            token = self.tokens[order[(position + offset) % len(order)]]
            try:
                return self.reader.read(token, sample_rng(self.order.seed, epoch, position), self.augment)
            except LaptnetError as exc:
                if not any(entry["sample_token"] == token for entry in skipped):
                    skipped.append({"sample_token": token, "reason": str(exc)})
                last = exc
        raise LaptnetError(f"no training sample could be read (--on-error skip); the last error: {last}")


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


def collate(samples: list) -> dict:
    """Stack a list of :meth:`SampleReader.read` dicts into torch tensors with a batch axis B."""
    import torch

    return {key: torch.from_numpy(np.stack([s[key] for s in samples])) for key in samples[0]}


def collate_eval(samples: list) -> dict:
    """:func:`collate` of the samples of :class:`EvalSamples` that loaded. Runs in loader workers, so
    it never raises: a failed sample makes the batch ``{"error": message}`` (stop) or is listed in
    ``"skipped"`` (JSON text of ``[{"index", "sample_token", "reason"}]``); with every sample of the
    batch skipped the batch holds ``"skipped"`` alone."""
    import json

    errors = [s["error"] for s in samples if "error" in s]
    if errors:
        return {"error": errors[0]}
    good = [s for s in samples if "skipped" not in s]
    batch = collate(good) if good else {}
    skipped = [{"index": int(s["index"]), "sample_token": s["sample_token"], "reason": s["skipped"]}
               for s in samples if "skipped" in s]
    if skipped:
        batch["skipped"] = json.dumps(skipped)
    return batch


def batch_problems(batch: dict) -> list:
    """Take the loader's notes out of a batch: raise LaptnetError for ``"error"``, return (and remove)
    the ``"skipped"`` list (empty when none)."""
    import json

    if "error" in batch:
        raise LaptnetError(batch["error"])
    return json.loads(batch.pop("skipped")) if "skipped" in batch else []
