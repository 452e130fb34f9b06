"""Closest-point, min-pooled sparse depth maps per camera (spec §4), and their reader.

LAPTNet lifts each image feature to 3D with the depth of the closest LiDAR point in its feature
cell. For a downsample factor d that is ``delta[r, c] = min z`` over the points whose projection
(u, v) in the *preprocessed* image has ``floor(v/d) == r`` and ``floor(u/d) == c`` (0 where none):
the paper's closest-point depth image followed by a min-pool with kernel d. Since
``floor(floor(v)/d) == floor(v/d)``, both steps collapse into one segment-min over pooled cells,
computed for every camera of a sample at once (flat key ``(cam*Hd + r)*Wd + c``) with
``np.minimum.at``: no full-resolution image is built. (With numpy 2, ``np.minimum.at`` measured
15-80x faster than a lexsort segment-min for this step; see bench/bench_depth.py and
docs/precompute-depth.md.)

Frames (nuscenes-format.md §3.2): each LiDAR point goes LiDAR -> ego (LiDAR time) -> global ->
ego (camera time, the camera sample_data's own ego_pose) -> camera, composed in float64.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from laptnet_cli.errors import LaptnetError
from laptnet_cli.shards import fixed_binary_column, fixed_binary_values, read_parquet_columns

#: Points with camera depth z <= MIN_DEPTH metres are dropped (spec §4; recorded as lidar.min_depth).
MIN_DEPTH = 1.0
FORMAT = "laptnet-depth"
DTYPE = "float16-le"


# --- numeric core (arrays in, arrays out) ------------------------------------------------------
@dataclass(frozen=True)
class Projected:
    """Points that landed in some camera's preprocessed image: camera index, pixel row/col, depth."""

    cam: np.ndarray  # (M,) int64 camera index
    row: np.ndarray  # (M,) int64 floor(v), 0 <= row < fH
    col: np.ndarray  # (M,) int64 floor(u), 0 <= col < fW
    z: np.ndarray  # (M,) float64 camera depth (> min_depth)

    @staticmethod
    def concatenate(parts) -> "Projected":
        parts = list(parts)
        return Projected(*(np.concatenate([getattr(p, f) for p in parts]) for f in ("cam", "row", "col", "z")))


def project_points(points, cam_from_points, intrinsics, final_dim, min_depth: float = MIN_DEPTH) -> Projected:
    """Project (N, 3+) points into C cameras at once; keep z > min_depth, 0 <= u < fW, 0 <= v < fH.

    ``cam_from_points`` (C, 4, 4) maps the points' frame into each camera frame (x right, y down,
    z forward); ``intrinsics`` (C, 3, 3) are the preprocessed K'. ``(u, v) = K' (x/z, y/z, 1)``;
    the point lies in pixel (floor(v), floor(u)). All in float64.
    """
    pts = np.asarray(points)[:, :3].astype(np.float64, copy=False)
    mats = np.asarray(cam_from_points, dtype=np.float64).reshape(-1, 4, 4)
    K = np.asarray(intrinsics, dtype=np.float64).reshape(-1, 3, 3)  # noqa: N806
    if len(K) != len(mats):
        raise ValueError(f"{len(mats)} camera transforms but {len(K)} intrinsics")
    f_h, f_w = final_dim
    # One (N, 3) @ (3, 3C) product gives, per camera, K'[0].p_cam, K'[1].p_cam and z = p_cam[2];
    # u = K'[0].p_cam / z is the spec's K' (x/z, y/z, 1) (K' is applied to the camera frame).
    proj = np.concatenate([K[:, :2, :] @ mats[:, :3, :], mats[:, 2:3, :]], axis=1)  # (C, 3, 4)
    # einsum, not matmul: a skinny product that multi-threaded BLAS makes slower and erratic.
    uvz = np.einsum("ni,ij->nj", pts, proj[:, :, :3].reshape(-1, 3).T) + proj[:, :, 3].reshape(-1)  # (N, 3C)
    uvz = uvz.reshape(len(pts), len(mats), 3)
    z = uvz[:, :, 2]
    with np.errstate(divide="ignore", invalid="ignore"):  # z <= 0 gives inf/nan: masked below
        u = uvz[:, :, 0] / z
        v = uvz[:, :, 1] / z
    inside = (z > min_depth) & (u >= 0) & (u < f_w) & (v >= 0) & (v < f_h)
    _, cam = np.nonzero(inside)  # row-major, the order of boolean indexing below
    return Projected(
        cam=cam.astype(np.int64),
        row=v[inside].astype(np.int64),  # truncation is floor here: v >= 0
        col=u[inside].astype(np.int64),
        z=z[inside],
    )


def pool_min_depth(projected: Projected, n_cams: int, final_dim, factors) -> dict[int, np.ndarray]:
    """Per factor d: float16 (n_cams, fH/d, fW/d) maps of the min depth per cell, 0 where empty."""
    f_h, f_w = final_dim
    out = {}
    for d in factors:
        h_d, w_d = f_h // d, f_w // d
        key = (projected.cam * h_d + projected.row // d) * w_d + projected.col // d
        flat = np.full(n_cams * h_d * w_d, np.inf)
        np.minimum.at(flat, key, projected.z)
        flat[np.isinf(flat)] = 0.0
        out[int(d)] = flat.reshape(n_cams, h_d, w_d).astype(np.float16)
    return out


def depth_maps(sweeps, cam_from_global, intrinsics, final_dim, factors, min_depth: float = MIN_DEPTH):
    """Pooled depth maps of one sample for all cameras, from one or more LiDAR sweeps.

    ``sweeps``: iterable of ``(points (N, 3+), global_from_lidar 4x4)``, each in its own LiDAR
    frame; ``cam_from_global`` (C, 4, 4) is ``inv(ego_from_cam) @ inv(global_from_ego@cam)``.
    Returns ``({d: float16 (C, fH/d, fW/d)}, n_points (C,) int64)``, n_points counting every
    projected point (all sweeps) that landed in the image.
    """
    cam_from_global = np.asarray(cam_from_global, dtype=np.float64).reshape(-1, 4, 4)
    n_cams = len(cam_from_global)
    parts = []
    for points, global_from_lidar in sweeps:
        cam_from_lidar = cam_from_global @ np.asarray(global_from_lidar, dtype=np.float64)
        parts.append(project_points(points, cam_from_lidar, intrinsics, final_dim, min_depth))
    if parts:
        proj = Projected.concatenate(parts)
    else:
        empty = np.zeros(0, dtype=np.int64)
        proj = Projected(empty, empty, empty, np.zeros(0))
    maps = pool_min_depth(proj, n_cams, final_dim, factors)
    return maps, np.bincount(proj.cam, minlength=n_cams).astype(np.int64)


# --- one sample of a dataset ---------------------------------------------------------------------
def camera_geometry(dataset, sample, preprocessing, cameras=None):
    """``cam_from_global`` (C, 4, 4) and K' (C, 3, 3) of a sample's cameras, float64.

    ``cam_from_global = inv(ego_from_cam) @ inv(global_from_ego@cam)``: the ego pose is the one of
    the camera's own sample_data (camera time), as in the devkit's ``map_pointcloud_to_image``.
    LaptnetError when a camera is missing or its image size differs from the preprocessing's.
    """
    from laptnet_cli.conventions import CAMERA_CHANNELS
    from laptnet_cli.geometry import invert_transform

    cameras = CAMERA_CHANNELS if cameras is None else cameras
    mats, intrinsics = [], []
    for channel in cameras:
        sd = dataset.channel_data(sample.token, channel)
        if (sd.width, sd.height) != tuple(preprocessing.image_size):
            raise LaptnetError(
                f"sample_data {sd.token} ({channel}, scene {sample.scene_name}): image is {sd.width} x {sd.height} "
                f"but the preprocessing is for {preprocessing.image_size[0]} x {preprocessing.image_size[1]}; "
                "all cameras must share one image size"
            )
        if sd.camera_intrinsic is None:
            raise LaptnetError(f"sample_data {sd.token} ({channel}): calibrated_sensor has no camera_intrinsic")
        mats.append(invert_transform(sd.ego_from_sensor()) @ invert_transform(sd.global_from_ego()))
        intrinsics.append(preprocessing.intrinsics(sd.camera_intrinsic))
    return np.stack(mats), np.stack(intrinsics)


@dataclass(frozen=True)
class LidarSettings:
    """Which points feed a depth map (spec §4), recorded as the manifest's ``lidar`` block."""

    nsweeps: int = 1
    min_distance: float = 0.0
    min_depth: float = MIN_DEPTH

    def __post_init__(self):
        if isinstance(self.nsweeps, bool) or int(self.nsweeps) != self.nsweeps or self.nsweeps < 1:
            raise LaptnetError(f"--nsweeps: must be a whole number >= 1, got {self.nsweeps}")
        if not (np.isfinite(self.min_distance) and self.min_distance >= 0):
            raise LaptnetError(f"--min-distance: must be a finite number >= 0, got {self.min_distance}")
        object.__setattr__(self, "nsweeps", int(self.nsweeps))
        object.__setattr__(self, "min_distance", float(self.min_distance))
        object.__setattr__(self, "min_depth", float(self.min_depth))

    def to_dict(self) -> dict:
        return {"nsweeps": self.nsweeps, "min_distance": self.min_distance, "min_depth": self.min_depth}


def sample_depth(dataset, sample, preprocessing, factors, lidar: LidarSettings):
    """``({d: float16 (6, fH/d, fW/d)}, n_points (6,))`` for one sample of a NuScenesDataset."""
    from laptnet_cli.conventions import LIDAR_CHANNEL
    from laptnet_cli.nuscenes import lidar_sweeps

    lidar_sd = dataset.channel_data(sample.token, LIDAR_CHANNEL)
    sweeps = lidar_sweeps(dataset, lidar_sd.token, lidar.nsweeps, lidar.min_distance)
    cam_from_global, intrinsics = camera_geometry(dataset, sample, preprocessing)
    return depth_maps(
        [(points, global_from_lidar) for points, global_from_lidar, _ in sweeps],
        cam_from_global, intrinsics, preprocessing.final_dim, factors, lidar.min_depth,
    )


# --- shards ----------------------------------------------------------------------------------------
def shard_table(tokens, maps_per_sample, n_points_per_sample, factors, cameras):
    """The Parquet table of one shard: one row per (sample, camera), cameras in ``cameras`` order."""
    import pyarrow as pa

    n_cams = len(cameras)
    columns = {
        "sample_token": pa.array(np.repeat(np.asarray(tokens, dtype=object), n_cams).tolist(), pa.string()),
        "camera": pa.array(list(cameras) * len(tokens), pa.string()),
        "n_points": pa.array(np.concatenate(n_points_per_sample) if tokens else np.zeros(0, np.int64), pa.int64()),
    }
    for d in factors:
        if tokens:
            stacked = np.concatenate([m[d] for m in maps_per_sample])
        else:
            stacked = np.zeros((0, 1, 1), np.float16)
        columns[f"depth_{d}"] = fixed_binary_column(np.ascontiguousarray(stacked, dtype="<f2"))
    return pa.table(columns)


# --- the stage: precompute-depth ---------------------------------------------------------------------
_WORKER: dict = {}


def _init_worker(dataroot, version, preprocessing, factors, lidar) -> None:
    """Worker set-up: reuse the dataset inherited through fork, else load it (spawn platforms)."""
    from laptnet_cli.runtime import worker_dataset

    dataset = worker_dataset(_WORKER.get("dataset"), dataroot, version)
    _WORKER.update(dataset=dataset, preprocessing=preprocessing, factors=factors, lidar=lidar)


def _work(token):
    w = _WORKER
    ds = w["dataset"]
    return sample_depth(ds, ds.sample(token), w["preprocessing"], w["factors"], w["lidar"])


def _check_samples(dataset, samples, preprocessing) -> None:
    """Fail before writing anything if a sample lacks a sensor or a camera has another image size."""
    from laptnet_cli.conventions import CAMERA_CHANNELS, LIDAR_CHANNEL

    want = tuple(preprocessing.image_size)
    for sample in samples:
        for channel in (LIDAR_CHANNEL,) + CAMERA_CHANNELS:
            token = sample.data.get(channel)
            if token is None:
                raise LaptnetError(
                    f"sample {sample.token} (scene {sample.scene_name}) has no {channel} key frame; "
                    "depth maps need LIDAR_TOP and all six cameras"
                )
            if channel != LIDAR_CHANNEL:
                sd = dataset.sample_data(token)
                if (sd.width, sd.height) != want:
                    raise LaptnetError(
                        f"sample_data {sd.token} ({channel}, scene {sample.scene_name}): image is {sd.width} x "
                        f"{sd.height} but other cameras are {want[0]} x {want[1]}; all cameras must share one image size"
                    )


def depth_header(dataset, preprocessing, factors, lidar, splits) -> dict:
    """The manifest's fixed keys (spec §4); also what decides whether a folder can be resumed."""
    from laptnet_cli.conventions import CAMERA_CHANNELS
    from laptnet_cli.shards import stage_header

    return {
        **stage_header(FORMAT, dataset, splits),
        "preprocessing": preprocessing.to_dict(),
        "downsample": list(factors),
        "lidar": lidar.to_dict(),
        "cameras": list(CAMERA_CHANNELS),
        "dtype": DTYPE,
        "columns": ["sample_token", "camera", "n_points"] + [f"depth_{d}" for d in factors],
    }


def precompute_depth(
    dataroot,
    version: str,
    out,
    splits=None,
    factors=(16,),
    lidar: LidarSettings = LidarSettings(),
    final_dim=None,
    resize=None,
    crop=None,
    workers: int = 1,
    shard_size: int = 1000,
    shard_index: int = 0,
    num_shards: int = 1,
    overwrite: bool = False,
    progress: bool = True,
    console=None,
) -> dict:
    """Write the depth shards of every selected sample (spec §4) and, when all are done, the manifest.

    Resumable: shards finished by an earlier run with the same settings are kept. Returns a summary
    dict (samples, computed, seconds, coverage per factor and camera, manifest path or None).
    """
    import time

    from rich.console import Console

    from laptnet_cli.conventions import CAMERA_CHANNELS
    from laptnet_cli.preprocessing import DEFAULT_FINAL_DIM, ImagePreprocessing, check_factors
    from laptnet_cli.runtime import describe_load, load_dataset, process_pool, progress_bar, worker_died
    from laptnet_cli.shards import ShardWriter, check_run_options, plan_shards

    console = console or Console(stderr=True)
    final_dim = tuple(DEFAULT_FINAL_DIM if final_dim is None else final_dim)
    factors = check_factors(final_dim, factors)
    check_run_options(workers, shard_size, shard_index, num_shards, overwrite)
    start = time.perf_counter()

    dataset = load_dataset(dataroot, version, console, progress)
    samples = dataset.selected_samples(splits)
    first = samples[0]
    if CAMERA_CHANNELS[0] not in first.data:
        raise LaptnetError(f"sample {first.token} (scene {first.scene_name}) has no {CAMERA_CHANNELS[0]} key frame")
    cam0 = dataset.sample_data(first.data[CAMERA_CHANNELS[0]])
    preprocessing = ImagePreprocessing.lss_eval((cam0.width, cam0.height), final_dim, resize, crop)
    _check_samples(dataset, samples, preprocessing)

    tokens = [s.token for s in samples]
    plan = plan_shards(tokens, shard_size)
    header = depth_header(dataset, preprocessing, factors, lidar, splits)
    writer = ShardWriter(out, header, ".parquet", plan, overwrite=overwrite)
    pending = writer.pending(shard_index, num_shards)
    todo = [t for i in pending for t in plan[i]]

    n_cams = len(CAMERA_CHANNELS)
    covered = {d: np.zeros(n_cams, np.int64) for d in factors}
    points_sum = np.zeros(n_cams, np.int64)
    computed = 0
    init_args = (str(dataset.dataroot), dataset.version, preprocessing, factors, lidar)

    def results():
        from concurrent.futures.process import BrokenProcessPool

        _WORKER["dataset"] = dataset  # reused in-process, inherited by forked workers; spawned ones reload it
        try:
            if workers == 1 or len(todo) <= 1:
                _init_worker(*init_args)
                for token in todo:
                    yield _work(token)
                return
            with process_pool(min(workers, len(todo)), _init_worker, init_args) as pool:
                yield from pool.map(_work, todo, chunksize=max(1, min(16, len(todo) // (4 * workers))))
        except BrokenProcessPool:
            raise LaptnetError(worker_died(writer.out_dir)) from None
        finally:
            _WORKER.clear()

    with progress_bar("depth", console, progress) as bar:
        task = bar.add_task("depth", total=len(todo), rate="")
        t0 = time.perf_counter()
        stream = results()
        try:
            for i in pending:
                maps_list, counts_list = [], []
                for _ in plan[i]:
                    maps, counts = next(stream)
                    maps_list.append(maps)
                    counts_list.append(counts)
                    for d in factors:
                        covered[d] += (maps[d] > 0).reshape(n_cams, -1).sum(axis=1)
                    points_sum += counts
                    computed += 1
                    rate = computed / max(time.perf_counter() - t0, 1e-9)
                    bar.update(task, advance=1, rate=f"{rate:.1f} samples/s")
                writer.write_table(i, shard_table(plan[i], maps_list, counts_list, factors, CAMERA_CHANNELS))
        finally:
            stream.close()
    manifest = writer.finalize()
    seconds = time.perf_counter() - start
    coverage = {}
    for d in factors:
        cells = computed * (final_dim[0] // d) * (final_dim[1] // d)
        coverage[d] = (covered[d] / cells).tolist() if cells else [float("nan")] * n_cams
    summary = {
        "samples": len(tokens),
        "computed": computed,
        "kept": sum(len(plan[i]) for i in range(len(plan)) if i % num_shards == shard_index) - computed,
        "shards": len(plan),
        "seconds": seconds,
        "samples_per_second": computed / seconds if seconds > 0 else 0.0,
        "coverage": coverage,
        "mean_points": (points_sum / computed).tolist() if computed else [float("nan")] * n_cams,
        "manifest": str(manifest) if manifest else None,
        "preprocessing": preprocessing.to_dict(),
        "out": str(writer.out_dir),
        "load_seconds": dataset.load_seconds,
        "load": describe_load(dataset),
    }
    if progress:
        print_summary(summary, factors, console)
    return summary


def print_summary(summary: dict, factors, console) -> None:
    """Samples, time, and the fraction of feature cells that got a depth, per camera and factor."""
    from rich.table import Table

    from laptnet_cli.conventions import CAMERA_CHANNELS

    console.print(
        f"{summary['samples']} samples in {summary['shards']} shard(s): {summary['computed']} computed, "
        f"{summary['kept']} kept from an earlier run, {summary['seconds']:.1f} s "
        f"({summary['samples_per_second']:.1f} samples/s; {summary['load']})"
    )
    if summary["computed"]:
        table = Table(title="feature cells with a depth (samples computed in this run)")
        table.add_column("camera")
        for d in factors:
            table.add_column(f"d={d}", justify="right")
        table.add_column("points/image", justify="right")
        for c, name in enumerate(CAMERA_CHANNELS):
            table.add_row(
                name, *[f"{100 * summary['coverage'][d][c]:.1f} %" for d in factors], f"{summary['mean_points'][c]:.0f}"
            )
        console.print(table)
    if summary["manifest"]:
        console.print(f"wrote {summary['manifest']}")
    else:
        console.print(f"{summary['out']}: shards of this job done; the manifest is written when every job has finished")


# --- reading ----------------------------------------------------------------------------------------
@dataclass(frozen=True)
class DepthSample:
    """The depth maps of one sample: ``maps[d]`` is (cameras, fH/d, fW/d), cameras in manifest order."""

    sample_token: str
    maps: dict
    n_points: np.ndarray


class DepthMaps:
    """Reader of a ``precompute-depth`` folder, checked against the caller's preprocessing.

    ``DepthMaps.open(out, preprocessing=prep)`` refuses (LaptnetError) a folder whose recorded
    preprocessing differs from ``prep``; iterate for samples in GT order, shard by shard (one shard
    in memory at a time), or ``get(token)`` for one sample.
    """

    def __init__(self, out, manifest: dict, factors, dtype):
        from pathlib import Path

        self.out = Path(out)
        self.manifest = manifest
        self.preprocessing = _recorded_preprocessing(self.out, manifest)
        self.cameras = tuple(manifest["cameras"])
        self.factors = tuple(factors)
        self.dtype = np.dtype(dtype)
        self._index = None
        self._cached = (None, None)

    @classmethod
    def open(cls, out, preprocessing=None, factors=None, dtype=np.float32, verify: bool = False) -> "DepthMaps":
        """Open a finished folder; ``factors`` None means all recorded ones; ``verify`` checks sha256s."""
        from pathlib import Path

        from laptnet_cli.shards import read_manifest, verify_shards

        manifest = read_manifest(out, FORMAT)
        where = Path(out) / "manifest.json"
        for key in ("preprocessing", "downsample", "cameras", "dtype"):
            if key not in manifest:
                raise LaptnetError(f"{where}: missing key '{key}'")
        if manifest["dtype"] != DTYPE:
            raise LaptnetError(f"{where}: dtype '{manifest['dtype']}' is not supported (this tool reads {DTYPE})")
        recorded = _recorded_preprocessing(out, manifest)
        if preprocessing is not None:
            preprocessing.ensure_same(recorded, str(where))
        have = [int(d) for d in manifest["downsample"]]
        if factors is None:
            factors = have
        else:
            factors = [int(d) for d in factors]
            missing = [d for d in factors if d not in have]
            if missing:
                raise LaptnetError(
                    f"{where}: no depth maps for --downsample {', '.join(map(str, missing))} "
                    f"(recorded: {', '.join(map(str, have))})"
                )
        if verify:
            verify_shards(out, manifest)
        return cls(out, manifest, factors, dtype)

    def __len__(self) -> int:
        return int(self.manifest["rows"]) // len(self.cameras)

    def shape(self, factor: int) -> tuple[int, int, int]:
        f_h, f_w = self.preprocessing.final_dim
        return (len(self.cameras), f_h // factor, f_w // factor)

    def _read_shard(self, k: int) -> list:
        shard = self.manifest["shards"][k]
        path = self.out / shard["file"]
        table = read_parquet_columns(path, ["sample_token", "camera", "n_points"] + [f"depth_{d}" for d in self.factors])
        n_cams = len(self.cameras)
        if table.num_rows != shard["rows"] or table.num_rows % n_cams:
            raise LaptnetError(f"{path}: {table.num_rows} rows, the manifest says {shard['rows']}")
        tokens = table.column("sample_token").to_pylist()[::n_cams]
        cams = table.column("camera").to_pylist()
        if cams != list(self.cameras) * len(tokens):
            raise LaptnetError(f"{path}: rows are not grouped by sample in the camera order {', '.join(self.cameras)}")
        counts = table.column("n_points").to_numpy().reshape(-1, n_cams)
        maps = {
            d: _decode(table.column(f"depth_{d}"), self.shape(d), path, d).astype(self.dtype).reshape((-1,) + self.shape(d))
            for d in self.factors
        }
        return [
            DepthSample(tok, {d: maps[d][i] for d in self.factors}, counts[i]) for i, tok in enumerate(tokens)
        ]

    def _shard(self, k: int) -> list:
        if self._cached[0] != k:
            self._cached = (k, self._read_shard(k))
        return self._cached[1]

    def __iter__(self):
        for k in range(len(self.manifest["shards"])):
            yield from self._read_shard(k)

    def sample_tokens(self) -> list:
        """All sample tokens in row order (reads only the token column of each shard)."""
        return [tok for k in range(len(self.manifest["shards"])) for tok in self._tokens_of(k)]

    def _tokens_of(self, k: int) -> list:
        path = self.out / self.manifest["shards"][k]["file"]
        return read_parquet_columns(path, ["sample_token"]).column("sample_token").to_pylist()[:: len(self.cameras)]

    def get(self, sample_token: str) -> DepthSample:
        """The maps of one sample; its shard is read (and kept) whole."""
        if self._index is None:
            self._index = {
                tok: (k, i) for k in range(len(self.manifest["shards"])) for i, tok in enumerate(self._tokens_of(k))
            }
        if sample_token not in self._index:
            raise LaptnetError(f"{self.out}: no depth maps for sample {sample_token}")
        k, i = self._index[sample_token]
        return self._shard(k)[i]


def _recorded_preprocessing(out, manifest):
    from pathlib import Path

    from laptnet_cli.preprocessing import ImagePreprocessing

    return ImagePreprocessing.from_dict(manifest.get("preprocessing"), str(Path(out) / "manifest.json"))


def _decode(column, shape, path, factor) -> np.ndarray:
    """(rows, Hd, Wd) float16 from a binary (or fixed-size list) column, without a row loop."""
    import pyarrow as pa

    n = len(column)
    cells = shape[1] * shape[2]
    arr = column.combine_chunks() if isinstance(column, pa.ChunkedArray) else column
    if pa.types.is_binary(arr.type) or pa.types.is_large_binary(arr.type):
        data = fixed_binary_values(arr, 2 * cells, path, f"depth_{factor}")  # float16 maps of Hd x Wd
        return data.view("<f2").reshape(n, shape[1], shape[2])
    if pa.types.is_fixed_size_list(arr.type) and arr.type.list_size == cells:
        return arr.flatten().to_numpy(zero_copy_only=False).astype("<f2").reshape(n, shape[1], shape[2])
    raise LaptnetError(f"{path}: column depth_{factor} has type {arr.type}, expected binary float16 maps")
