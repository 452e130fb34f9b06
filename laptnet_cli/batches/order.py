"""The order of training: which samples each step reads, and every random draw as a function of (seed, step).

Why: a run stopped and resumed must read and draw exactly what an uninterrupted one did."""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np

from laptnet_cli.batches.collate import collate
from laptnet_cli.errors import LaptnetError

if TYPE_CHECKING:
    from laptnet_cli.batches.augment import Augment
    from laptnet_cli.batches.reader import SampleReader

# --- the order of samples ---------------------------------------------------------------------------


#: The streams of :func:`torch_seed`: what a torch.Generator seeded with it draws.
STOCHASTIC_DEPTH_STREAM, TRAIN_LOADER_STREAM, VAL_LOADER_STREAM = 0x5D, 0x71, 0x7A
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


def torch_seed(seed: int, step: int, rank: int, stream: int) -> int:
    """A seed (63 bits) for a torch.Generator, a pure function of (seed, step, rank, stream).

    The training loop seeds the model's stochastic-depth generator with it before every step and
    the DataLoaders' own generators (what an iterator draws its workers' base seed from) with the
    step it starts at, so no draw depends on torch's global generator, on a resume or on the
    number of loader workers. (The loading code itself draws only from :func:`sample_rng`.)
    """
    state = np.random.SeedSequence([int(seed), int(step), int(rank), int(stream)]).generate_state(1, np.uint64)
    return int(state[0] >> np.uint64(1))


#: The per-camera arrays of a sample (and its ``depth_<d>`` maps), cut by ``--ncams``.
CAMERA_KEYS = ("images", "inv_intrinsics", "grid_from_cam")
CAMERA_DRAW_STREAM = 0xCA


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
        ncams: int | None = None,
    ):
        self.reader, self.tokens, self.order = reader, list(tokens), order
        self.ncams = ncams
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
                samples[-1] = self._cameras_of(samples[-1], epoch, base + b)
        except LaptnetError as exc:
            return {"error": str(exc)}
        batch = collate(samples)
        if skipped:
            import json

            batch["skipped"] = json.dumps(skipped)
        return batch

    def camera_draw(self, epoch: int, position: int, cameras: int) -> np.ndarray | None:
        """``--ncams K``: the K cameras (sorted indices of ``cameras``) the sample at ``position`` of
        ``epoch`` sees, from a generator of (seed, epoch, position) of its own (the augmentation
        draws stay those of a run with all cameras); None with all cameras."""
        if self.ncams is None or self.ncams >= cameras:
            return None
        rng = np.random.default_rng([self.order.seed, int(epoch), int(position), CAMERA_DRAW_STREAM])
        return np.sort(rng.choice(cameras, self.ncams, replace=False))

    def _cameras_of(self, sample: dict, epoch: int, position: int) -> dict:
        """The sample with only the cameras of :meth:`camera_draw` (the camera axis of its images,
        camera geometry and depth maps; LiDAR points and the target are the sample's)."""
        if self.ncams is None or not any(key in sample for key in CAMERA_KEYS):
            return sample
        cameras = len(sample["grid_from_cam"] if "grid_from_cam" in sample else sample["images"])
        keep = self.camera_draw(epoch, position, cameras)
        if keep is None:
            return sample
        return {k: (np.ascontiguousarray(v[keep]) if k in CAMERA_KEYS or k.startswith("depth_") else v)
                for k, v in sample.items()}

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
