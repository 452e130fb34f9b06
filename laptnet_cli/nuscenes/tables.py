"""Reading the tables of a nuScenes-format folder into a compact, indexed dataset (spec §1).

Why not the devkit: it keeps every record of every table as a Python dict (v1.0-trainval has about
2.6 M sample_data and ego_pose records) and validates almost nothing. Here each table is read
once, only what the pipeline uses is kept (key frames of every channel and the LIDAR_TOP sweep
chain; camera and radar sweeps are dropped), annotations become numpy columns, and bad input
stops with a one-line message that names the file, the record and the field.
"""

from __future__ import annotations

import gc
import hashlib
import json
import os
import pickle
import time
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from laptnet_cli import __version__
from laptnet_cli.conventions import LIDAR_CHANNEL
from laptnet_cli.errors import LaptnetError
from laptnet_cli.geometry import rigid_transform
from laptnet_cli.nuscenes.jsonfile import read_json
from laptnet_cli.nuscenes.splits import assign_splits, split_lists

REQUIRED_TABLES = (
    "category", "attribute", "visibility", "instance", "sensor", "calibrated_sensor", "ego_pose",
    "log", "scene", "sample", "sample_data", "sample_annotation", "map",
)


@dataclass(frozen=True)
class Scene:
    token: str
    name: str
    description: str
    log_token: str
    location: str
    split: str
    nbr_samples: int
    first_sample_token: str


@dataclass(frozen=True)
class Sample:
    """A key frame. ``data`` maps channel -> key-frame sample_data token (as the devkit builds it)."""

    token: str
    timestamp: int
    scene_token: str
    scene_name: str
    scene_description: str
    location: str
    split: str
    data: dict
    prev: str
    next: str


@dataclass(frozen=True)
class SampleData:
    """One sensor reading with its calibration (sensor -> ego) and ego pose (ego -> global)."""

    token: str
    sample_token: str
    channel: str
    modality: str
    filename: str
    timestamp: int
    is_key_frame: bool
    width: int
    height: int
    prev: str
    next: str
    ego_translation: np.ndarray
    ego_rotation: np.ndarray
    sensor_translation: np.ndarray
    sensor_rotation: np.ndarray
    camera_intrinsic: np.ndarray | None

    def global_from_ego(self) -> np.ndarray:
        """4x4 ego -> global at this reading's timestamp."""
        return rigid_transform(self.ego_rotation, self.ego_translation)

    def ego_from_sensor(self) -> np.ndarray:
        """4x4 sensor -> ego (the calibrated_sensor record)."""
        return rigid_transform(self.sensor_rotation, self.sensor_translation)


@dataclass(frozen=True)
class Boxes:
    """The 3D boxes of one sample in the global frame, as numpy columns."""

    translation: np.ndarray  # (N, 3) box centre, global metres
    size: np.ndarray  # (N, 3) [width, length, height]; length runs along the heading
    rotation: np.ndarray  # (N, 4) wxyz, global
    visibility: np.ndarray  # (N,) int, 0 for an empty token
    category: list = field(default_factory=list)
    token: list = field(default_factory=list)
    instance_token: list = field(default_factory=list)

    def __len__(self) -> int:
        return len(self.token)


def _check_fields(path: Path, records: list, fields: tuple) -> None:
    """One pass over a table: every record is an object holding every needed field."""
    for i, rec in enumerate(records):
        if not isinstance(rec, dict):
            raise LaptnetError(f"{path}: record {i} is not a JSON object")
        for name in fields:
            if name not in rec:
                token = rec.get("token", "?")
                raise LaptnetError(f"{path}: record {i} (token {token}) has no field '{name}'")


def _vectors(path: Path, records: list, name: str, length: int) -> np.ndarray:
    """Field ``name`` of every record as one (N, length) float64 array, checked in bulk.

    Finite values; for ``rotation`` (a quaternion) also a non-zero norm. The slow per-record scan
    runs only to name the first bad record when the bulk check fails.
    """
    quaternion = name == "rotation"

    def good(arr: np.ndarray) -> bool:
        if arr.shape[-1:] != (length,) or not np.isfinite(arr).all():
            return False
        return not quaternion or bool((np.linalg.norm(arr, axis=-1) > 1e-9).all())

    try:
        arr = np.array([rec[name] for rec in records], dtype=np.float64).reshape(len(records), -1)
        if good(arr):
            return arr
    except (TypeError, ValueError):
        pass
    what = "a quaternion (w, x, y, z) of 4 finite numbers, not all zero" if quaternion else f"{length} finite numbers"
    for rec in records:
        try:
            if good(np.asarray(rec[name], dtype=np.float64)):
                continue
        except (TypeError, ValueError):
            pass
        raise LaptnetError(f"{path}: record {rec.get('token', '?')} field '{name}' must be {what}")
    return np.zeros((0, length))


def _timestamp(path: Path, rec: dict) -> int:
    value = rec["timestamp"]
    if isinstance(value, bool) or not isinstance(value, (int, float)) or value != value:
        raise LaptnetError(f"{path}: record {rec.get('token', '?')} field 'timestamp' must be an integer "
                           "(microseconds)")
    return int(value)


def _no_key_frame(sample: Sample, channel: str, why: str = "") -> LaptnetError:
    reason = f"; {why}" if why else ""
    return LaptnetError(f"sample {sample.token} (scene {sample.scene_name}) has no {channel} key frame{reason}")


CACHE_FORMAT = 2


def index_cache_path(version_dir: Path) -> Path | None:
    """Where the index of a version folder is cached, or None when caching is off.

    ``$LAPTNET_CACHE_DIR`` (default ``~/.cache/laptnet``; empty string: no cache). The key covers
    the folder, the tool version, and for every table and ``splits.json`` its size, inode, mtime and
    ctime: ctime changes on every write and cannot be set back (an edit that keeps the size and
    restores the mtime, as ``rsync -t`` or ``touch -r`` can, still misses the cache).
    """
    root = os.environ.get("LAPTNET_CACHE_DIR")
    if root == "":
        return None
    root_dir = Path(root) if root else Path.home() / ".cache" / "laptnet"
    stats = []
    for name in REQUIRED_TABLES + ("splits",):
        path = version_dir / f"{name}.json"
        if path.exists():
            st = path.stat()
            stats.append((name, st.st_size, st.st_ino, st.st_mtime_ns, st.st_ctime_ns))
    key = json.dumps([str(version_dir), stats, __version__, CACHE_FORMAT])
    return root_dir / f"index-{hashlib.sha256(key.encode()).hexdigest()[:32]}.pkl"


class NuScenesDataset:
    """An indexed nuScenes-format dataset: ``NuScenesDataset(dataroot, version)``.

    Loads the 13 tables of ``DATAROOT/<version>/`` once and caches the resulting index (see
    :func:`index_cache_path`), so that later commands on the same folder start in a second or two;
    ``load_seconds`` says how long loading took and ``from_cache`` whether the cache served it.
    """

    def __init__(self, dataroot, version: str, use_cache: bool = True, on_table=None):
        """``on_table(name, nbytes)`` is called before each table is parsed (for progress display)."""
        start = time.perf_counter()
        self._on_table = on_table
        self.dataroot = Path(dataroot).expanduser().resolve()
        self.version = version
        if not self.dataroot.is_dir():
            raise LaptnetError(f"{dataroot}: no such dataset folder")
        self.version_dir = self.dataroot / version
        if not self.version_dir.is_dir():
            found = sorted(p.name for p in self.dataroot.iterdir() if p.is_dir() and (p / "scene.json").exists())
            hint = f" (found: {', '.join(found)})" if found else " (no folder with scene.json found)"
            raise LaptnetError(f"{self.version_dir}: no such version folder{hint}")
        for name in REQUIRED_TABLES:
            if not (self.version_dir / f"{name}.json").exists():
                raise LaptnetError(f"{self.version_dir / (name + '.json')}: table missing")
        self._maps: dict = {}
        cache = index_cache_path(self.version_dir) if use_cache else None
        self.from_cache = cache is not None and self._load_cache(cache)
        if not self.from_cache:
            self._index_small_tables()
            self._index_sample_data()
            self._index_annotations()
            self._index_scenes_and_samples()
            gc.collect()
            if cache is not None:
                self._save_cache(cache)
        self._on_table = None
        self.load_seconds = time.perf_counter() - start

    _NOT_CACHED = ("_maps", "from_cache", "load_seconds", "dataroot", "version", "version_dir", "_on_table",
                   "_category_index")
    #: What the index is: every attribute the loading steps set, with its type. A cache file must hold
    #: exactly these (anything else is a damaged or foreign pickle: a miss, never a crash later).
    _CACHED = {
        "_calib": dict, "_instance_category": dict, "_log_location": dict, "_pose_row": dict,
        "_pose_translation": np.ndarray, "_pose_rotation": np.ndarray, "_sample_data": dict, "_key_frames": dict,
        "_ann_translation": np.ndarray, "_ann_size": np.ndarray, "_ann_rotation": np.ndarray,
        "_ann_visibility": np.ndarray, "_ann_token": list, "_ann_instance": list, "_ann_category": list,
        "_ann_by_sample": dict, "_scenes": dict, "_samples": dict, "_ordered": list,
    }

    def _load_cache(self, path: Path) -> bool:
        try:
            with open(path, "rb") as f:
                gc.disable()
                try:
                    state = pickle.load(f)
                finally:
                    gc.enable()
        except Exception:  # unreadable, truncated, foreign: any failure is a cache miss
            return False
        if not isinstance(state, dict) or state.get("_cache_format") != CACHE_FORMAT:
            return False
        state.pop("_cache_format")
        if set(state) != set(self._CACHED) or not all(isinstance(state[k], t) for k, t in self._CACHED.items()):
            return False
        self.__dict__.update(state)
        return True

    def _save_cache(self, path: Path) -> None:
        """Best effort: a read-only or full cache folder (or a file in its place) only costs the next
        load its speed. Temporaries of writers killed mid-write are removed on the way."""
        from laptnet_cli.shards import remove_stale_temporaries

        state = {k: self.__dict__[k] for k in self._CACHED}
        state["_cache_format"] = CACHE_FORMAT
        tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            remove_stale_temporaries(path.parent, ".index-*.pkl.tmp-*")
            with open(tmp, "wb") as f:
                pickle.dump(state, f, protocol=pickle.HIGHEST_PROTOCOL)
            os.replace(tmp, path)
        except OSError:
            try:
                tmp.unlink(missing_ok=True)
            except OSError:
                pass

    # -- loading ---------------------------------------------------------------------------
    def _table(self, name: str, fields: tuple) -> tuple[Path, list]:
        path = self.version_dir / f"{name}.json"
        if self._on_table is not None:
            self._on_table(name, path.stat().st_size if path.exists() else 0)
        records = read_json(path, list, missing="table missing")
        _check_fields(path, records, fields)
        return path, records

    def _index_small_tables(self) -> None:
        _, sensors = self._table("sensor", ("token", "channel", "modality"))
        sensor_by_token = {s["token"]: s for s in sensors}
        path, calibs = self._table("calibrated_sensor", ("token", "sensor_token", "translation", "rotation"))
        self._calib = {}
        calib_t = _vectors(path, calibs, "translation", 3)
        calib_q = _vectors(path, calibs, "rotation", 4)
        for rec, t, q in zip(calibs, calib_t, calib_q, strict=True):
            sensor = sensor_by_token.get(rec["sensor_token"])
            if sensor is None:
                raise LaptnetError(f"{path}: record {rec['token']} references unknown sensor_token "
                                   f"{rec['sensor_token']}")
            intrinsic = rec.get("camera_intrinsic") or None
            if intrinsic is not None:
                try:
                    intrinsic = np.asarray(intrinsic, dtype=np.float64)
                except (TypeError, ValueError):
                    intrinsic = np.zeros(0)
                if intrinsic.shape != (3, 3):
                    raise LaptnetError(f"{path}: record {rec['token']} camera_intrinsic must be a 3x3 matrix")
                # NaN would project no point at all (depth maps silently empty); a singular K has no inverse
                if not np.isfinite(intrinsic).all() or abs(np.linalg.det(intrinsic)) < 1e-12:
                    raise LaptnetError(f"{path}: record {rec['token']} camera_intrinsic must be an invertible 3x3 "
                                       "matrix of finite numbers")
            self._calib[rec["token"]] = (
                sensor["channel"],
                sensor["modality"],
                t,
                q,
                intrinsic,
            )
        _, categories = self._table("category", ("token", "name"))
        category_name = {c["token"]: c["name"] for c in categories}
        path, instances = self._table("instance", ("token", "category_token"))
        self._instance_category = {}
        for rec in instances:
            if rec["category_token"] not in category_name:
                raise LaptnetError(f"{path}: record {rec['token']} references unknown category_token")
            self._instance_category[rec["token"]] = category_name[rec["category_token"]]
        _, logs = self._table("log", ("token",))
        self._log_location = {rec["token"]: rec.get("location", "") for rec in logs}
        self._table("map", ("token", "log_tokens"))
        self._table("attribute", ("token",))
        self._table("visibility", ("token",))

    def _index_sample_data(self) -> None:
        path, records = self._table(
            "sample_data",
            ("token", "sample_token", "ego_pose_token", "calibrated_sensor_token", "timestamp", "is_key_frame",
             "filename"),
        )
        kept = {}
        for rec in records:
            calib = self._calib.get(rec["calibrated_sensor_token"])
            if calib is None:
                raise LaptnetError(
                    f"{path}: record {rec['token']} references unknown calibrated_sensor_token "
                    f"{rec['calibrated_sensor_token']}"
                )
            if rec["is_key_frame"] or calib[0] == LIDAR_CHANNEL:
                _timestamp(path, rec)
                kept[rec["token"]] = rec
        del records
        gc.collect()
        needed_poses = {rec["ego_pose_token"] for rec in kept.values()}
        pose_path, poses = self._table("ego_pose", ("token", "translation", "rotation"))
        poses = [rec for rec in poses if rec["token"] in needed_poses]
        self._pose_row = {rec["token"]: i for i, rec in enumerate(poses)}
        self._pose_translation = _vectors(pose_path, poses, "translation", 3)
        self._pose_rotation = _vectors(pose_path, poses, "rotation", 4)
        del poses
        for rec in kept.values():
            if rec["ego_pose_token"] not in self._pose_row:
                raise LaptnetError(f"{path}: record {rec['token']} references unknown ego_pose_token "
                                   f"{rec['ego_pose_token']}")
        self._sample_data = kept
        self._key_frames: dict[str, dict] = {}
        for rec in kept.values():
            if rec["is_key_frame"]:
                channel = self._calib[rec["calibrated_sensor_token"]][0]
                self._key_frames.setdefault(rec["sample_token"], {})[channel] = rec["token"]

    def _index_annotations(self) -> None:
        path, records = self._table(
            "sample_annotation", ("token", "sample_token", "instance_token", "translation", "size", "rotation")
        )
        n = len(records)
        self._ann_translation = _vectors(path, records, "translation", 3)
        self._ann_size = _vectors(path, records, "size", 3)
        self._ann_rotation = _vectors(path, records, "rotation", 4)
        self._ann_visibility = np.zeros(n, dtype=np.int64)
        self._ann_token, self._ann_instance, self._ann_category = [], [], []
        by_sample: dict[str, list] = {}
        for i, rec in enumerate(records):
            vis = rec.get("visibility_token", "") or ""
            if vis:
                if not str(vis).isdigit():
                    raise LaptnetError(f"{path}: record {rec['token']} visibility_token '{vis}' is not '' or an "
                                       "integer")
                self._ann_visibility[i] = int(vis)
            category = self._instance_category.get(rec["instance_token"])
            if category is None:
                raise LaptnetError(f"{path}: record {rec['token']} references unknown instance_token "
                                   f"{rec['instance_token']}")
            self._ann_token.append(rec["token"])
            self._ann_instance.append(rec["instance_token"])
            self._ann_category.append(category)
            by_sample.setdefault(rec["sample_token"], []).append(i)
        self._ann_by_sample = {k: np.asarray(v, dtype=np.int64) for k, v in by_sample.items()}

    def _index_scenes_and_samples(self) -> None:
        path, scenes = self._table("scene", ("token", "name", "log_token"))
        names = [s["name"] for s in scenes]
        splits = assign_splits(names, split_lists(self.version_dir, self.version, names))
        self._scenes = {}
        for rec in scenes:
            if rec["log_token"] not in self._log_location:
                raise LaptnetError(f"{path}: record {rec['token']} references unknown log_token {rec['log_token']}")
            self._scenes[rec["token"]] = Scene(
                token=rec["token"],
                name=rec["name"],
                description=rec.get("description", "") or "",
                log_token=rec["log_token"],
                location=self._log_location[rec["log_token"]],
                split=splits[rec["name"]],
                nbr_samples=int(rec.get("nbr_samples", 0) or 0),
                first_sample_token=rec.get("first_sample_token", ""),
            )
        path, samples = self._table("sample", ("token", "timestamp", "scene_token"))
        self._samples = {}
        for rec in samples:
            scene = self._scenes.get(rec["scene_token"])
            if scene is None:
                raise LaptnetError(f"{path}: record {rec['token']} references unknown scene_token {rec['scene_token']}")
            self._samples[rec["token"]] = Sample(
                token=rec["token"],
                timestamp=_timestamp(path, rec),
                scene_token=scene.token,
                scene_name=scene.name,
                scene_description=scene.description,
                location=scene.location,
                split=scene.split,
                data=self._key_frames.get(rec["token"], {}),
                prev=rec.get("prev", ""),
                next=rec.get("next", ""),
            )
        self._ordered = sorted(self._samples.values(), key=lambda s: (s.scene_name, s.timestamp, s.token))

    # -- queries ---------------------------------------------------------------------------
    @property
    def scenes(self) -> list[Scene]:
        """Scenes sorted by name."""
        return sorted(self._scenes.values(), key=lambda s: s.name)

    @property
    def split_names(self) -> list[str]:
        """Split names that apply to this version (from splits.json or the official lists)."""
        return list(split_lists(self.version_dir, self.version))

    def samples(self, splits: Iterable[str] | None = None) -> list[Sample]:
        """Key frames ordered by scene name, then timestamp; only the given splits when set."""
        if splits is None:
            return list(self._ordered)
        wanted = list(splits)
        known = set(self.split_names)
        for name in wanted:
            if name not in known:
                raise LaptnetError(f"--split: unknown split '{name}' for {self.version} (known: "
                                   f"{', '.join(sorted(known))})")
        wanted_set = set(wanted)
        return [s for s in self._ordered if s.split in wanted_set]

    def selected_samples(self, splits: Iterable[str] | None = None) -> list[Sample]:
        """:meth:`samples`, refusing a selection that holds none (what every stage runs on)."""
        samples = self.samples(splits)
        if not samples and splits:
            raise LaptnetError(f"--split: split(s) {', '.join(splits)} of {self.version_dir} hold no samples")
        if not samples:
            raise LaptnetError(f"{self.version_dir / 'sample.json'}: the dataset holds no samples")
        return samples

    def sample(self, token: str) -> Sample:
        try:
            return self._samples[token]
        except KeyError:
            raise LaptnetError(f"unknown sample token {token}") from None

    def sample_data(self, token: str) -> SampleData:
        rec = self._sample_data.get(token)
        if rec is None:
            raise LaptnetError(f"unknown or unindexed sample_data token {token} (camera/radar sweeps are not kept)")
        channel, modality, s_t, s_q, intrinsic = self._calib[rec["calibrated_sensor_token"]]
        row = self._pose_row[rec["ego_pose_token"]]
        e_t, e_q = self._pose_translation[row], self._pose_rotation[row]
        return SampleData(
            token=rec["token"],
            sample_token=rec["sample_token"],
            channel=channel,
            modality=modality,
            filename=rec["filename"],
            timestamp=int(rec["timestamp"]),
            is_key_frame=bool(rec["is_key_frame"]),
            width=int(rec.get("width", 0) or 0),
            height=int(rec.get("height", 0) or 0),
            prev=rec.get("prev", ""),
            next=rec.get("next", ""),
            ego_translation=e_t,
            ego_rotation=e_q,
            sensor_translation=s_t,
            sensor_rotation=s_q,
            camera_intrinsic=intrinsic,
        )

    def has_sample_data(self, token: str) -> bool:
        return token in self._sample_data

    def channel_data(self, sample_token: str, channel: str) -> SampleData:
        """The key-frame reading of ``channel`` for a sample (LaptnetError when the sample has none)."""
        sample = self.sample(sample_token)
        token = sample.data.get(channel)
        if token is None:
            raise _no_key_frame(sample, channel)
        return self.sample_data(token)

    @staticmethod
    def require_key_frames(samples: Iterable[Sample], channels: Iterable[str], why: str = "") -> None:
        """LaptnetError naming the first sample without a key frame of one of ``channels`` (and ``why``
        they are needed): stages call it before they write anything."""
        channels = tuple(channels)
        for sample in samples:
            for channel in channels:
                if channel not in sample.data:
                    raise _no_key_frame(sample, channel, why)

    def box_columns(self, sample_token: str) -> tuple:
        """``(translation, size, rotation, visibility, category)`` of a sample's boxes as arrays, in
        :meth:`annotations` order; ``category`` indexes :meth:`category_names`. What gen-gt needs,
        without the per-box lists of :meth:`annotations`."""
        return self.box_columns_many([sample_token])[:5]

    def box_columns_many(self, sample_tokens) -> tuple:
        """:meth:`box_columns` of several samples, concatenated in their order, and the number of
        boxes of each: ``(translation, size, rotation, visibility, category, counts)``."""
        empty = np.zeros(0, dtype=np.int64)
        parts = [self._ann_by_sample.get(token, empty) for token in sample_tokens]
        idx = np.concatenate(parts) if parts else empty
        counts = np.array([len(p) for p in parts], dtype=np.int64)
        return (self._ann_translation[idx], self._ann_size[idx], self._ann_rotation[idx], self._ann_visibility[idx],
                self._category_codes()[1][idx], counts)

    def category_names(self) -> list[str]:
        """The distinct category names of the annotations (first-seen order): what :meth:`box_columns`
        indexes. Derived once (0.1 s per million annotations); call it before forking workers."""
        return self._category_codes()[0]

    def _category_codes(self) -> tuple:
        if "_category_index" not in self.__dict__:  # derived from the cached lists, not cached itself
            codes: dict[str, int] = {}
            index = np.fromiter((codes.setdefault(c, len(codes)) for c in self._ann_category), np.int64,
                                len(self._ann_category))
            self._category_index = (list(codes), index)
        return self._category_index

    def annotations(self, sample_token: str) -> Boxes:
        idx = self._ann_by_sample.get(sample_token, np.zeros(0, dtype=np.int64))
        return Boxes(
            translation=self._ann_translation[idx],
            size=self._ann_size[idx],
            rotation=self._ann_rotation[idx],
            visibility=self._ann_visibility[idx],
            category=[self._ann_category[i] for i in idx],
            token=[self._ann_token[i] for i in idx],
            instance_token=[self._ann_instance[i] for i in idx],
        )

    @property
    def locations(self) -> list[str]:
        """Locations of the scenes, sorted."""
        return sorted({s.location for s in self._scenes.values()})

    def map(self, location: str):
        """The map expansion of a location (``maps/expansion/<location>.json``), loaded once."""
        from laptnet_cli.nuscenes.maps import MapExpansion

        if location not in self._maps:
            self._maps[location] = MapExpansion(self.dataroot / "maps" / "expansion" / f"{location}.json")
        return self._maps[location]
