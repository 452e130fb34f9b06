"""Sharded output folders (spec §3, §4): atomic shards, progress records, resume, manifest last.

Layout of an output folder::

    OUT/part-00000.parquet ...    finished shards (always written to a temporary name, then renamed)
    OUT/.laptnet/header.json      the settings of the run that owns the folder
    OUT/.laptnet/part-00000.json  one progress record per finished shard: rows, sha256, hash of its keys
    OUT/.laptnet/lock             flock'ed by the run writing the folder (:class:`OutputLock`)
    OUT/manifest.json             written last and atomically, once every shard of the plan is done

Why this shape: a folder without a valid manifest is unfinished, whatever else it holds; a re-run
keeps every shard whose record, settings and checksum still match and redoes the rest; jobs of a
cluster array (``--shard-index i --num-shards n``) share the folder with no coordination, and
whichever finishes last writes the manifest.
"""

from __future__ import annotations

import errno
import hashlib
import io
import json
import os
import re
import shutil
import uuid
import zipfile
from pathlib import Path

import numpy as np

from laptnet_cli.errors import LaptnetError
from laptnet_cli.outputs import STATE_DIR

MANIFEST = "manifest.json"


def sha256_file(path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def _sha256_json(obj) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True, separators=(",", ":")).encode()).hexdigest()


def _fsync_dir(path: Path) -> None:
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def _temp_name(final: Path) -> Path:
    return final.with_name(f".{final.name}.tmp-{os.getpid()}-{uuid.uuid4().hex[:8]}")


_TEMP_PID = re.compile(r"\.tmp-(\d+)(?:-[0-9a-f]+)?$")


def pid_alive(pid: int) -> bool:
    """True when a process ``pid`` exists (of any user)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's process: alive
        return True
    except OSError:
        return False
    return True


def remove_stale_temporaries(folder: Path, pattern: str = ".*.tmp-*", everything: bool = False,
                              min_age: float = 60.0) -> int:
    """Delete temporary files in ``folder`` left by writers that were killed (kill -9, power loss).

    A temporary's name carries its writer's pid. ``everything``: the caller holds the folder's
    exclusive lock, so no other writer exists and every temporary is stale. Otherwise one is stale
    when no local process has its pid and it has not changed for ``min_age`` seconds (the folder
    may be shared with other machines, whose pids mean nothing here). Best effort."""
    import time

    removed = 0
    try:
        candidates = list(Path(folder).glob(pattern))
    except OSError:
        return 0
    for path in candidates:
        match = _TEMP_PID.search(path.name)
        if match is None:
            continue
        pid = int(match.group(1))
        try:
            if not everything and (pid == os.getpid() or pid_alive(pid) or
                                   time.time() - path.stat().st_mtime < min_age):
                continue
            path.unlink()
            removed += 1
        except OSError:
            pass
    return removed


def owned_name(name: str) -> bool:
    """Whether a name inside an output folder is one a laptnet stage writes."""
    return name in (MANIFEST, STATE_DIR) or name.startswith("part-") or (name.startswith(".") and ".tmp-" in name)


def check_out_folder(out: Path) -> None:
    """``out`` is absent, or a folder holding nothing but laptnet output (else LaptnetError)."""
    if out.exists() and not out.is_dir():
        raise LaptnetError(f"{out}: exists and is not a folder; choose another --out")
    if out.is_dir():
        foreign = sorted(p.name for p in out.iterdir() if not owned_name(p.name))
        if foreign:
            raise LaptnetError(
                f"{out}: a laptnet output folder that also holds files no laptnet command wrote "
                f"({', '.join(foreign[:3])}{', ...' if len(foreign) > 3 else ''}); move them out or choose another "
                "--out (nothing was written)"
            )


class OutputLock:
    """An advisory lock (``flock``) on ``FOLDER/.laptnet/<name>``, held by the run writing the folder.

    Why: two runs writing one folder at once replace each other's shards and records. The lock is
    non-blocking (the second run stops at once with a message naming the folder) and the kernel
    releases it when its holder exits in any way, kill -9 included, so a stale lock file never
    blocks. ``shared=True`` is for the jobs of one array, which share a folder by design; each also
    takes an exclusive lock of its own job index. On storage where the lock file cannot be created
    (read-only), no lock is taken: nothing can be written there by anyone.
    """

    def __init__(self, folder, name: str = "lock", shared: bool = False):
        self.folder = Path(folder).expanduser().absolute()
        self.path = self.folder / STATE_DIR / name
        self.shared = shared
        self._fd = None

    def acquire(self) -> OutputLock:
        import fcntl

        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as exc:
            if exc.errno not in (errno.EROFS, errno.EACCES, errno.EPERM):
                raise LaptnetError(f"{exc.filename or self.path}: cannot write the output folder "
                                   f"({exc.strerror or exc})") from None
            try:
                fd = os.open(self.path, os.O_RDONLY)  # read-only storage: still see a holder elsewhere
            except OSError:
                return self
        try:
            fcntl.flock(fd, (fcntl.LOCK_SH if self.shared else fcntl.LOCK_EX) | fcntl.LOCK_NB)
        except OSError as exc:
            holder = _read_pid(fd)
            os.close(fd)
            if exc.errno not in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
                raise LaptnetError(f"{self.path}: cannot lock ({exc.strerror or exc})") from None
            raise LaptnetError(
                f"{self.folder}: another laptnet run{f' (pid {holder})' if holder else ''} is writing this folder "
                f"(it holds {self.path}); wait for it to end or choose another --out"
            ) from None
        if not self.shared:
            try:
                os.ftruncate(fd, 0)
                os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
            except OSError:
                pass
        self._fd = fd
        return self

    def release(self) -> None:
        if self._fd is not None:
            os.close(self._fd)  # closing the descriptor releases the flock
            self._fd = None

    def __enter__(self) -> OutputLock:
        return self.acquire()

    def __exit__(self, *exc) -> None:
        self.release()

    def __del__(self):
        self.release()


def _read_pid(fd: int) -> int | None:
    try:
        text = os.pread(fd, 32, 0).decode().strip()
        return int(text) if text.isdigit() else None
    except (OSError, ValueError):
        return None


class FolderLocks:
    """The locks of one writing run: :class:`OutputLock` ``lock`` on the folder (shared between the
    jobs of an array) plus, in an array, an exclusive lock of the job index."""

    def __init__(self, folder, shard_index: int = 0, num_shards: int = 1):
        self._locks = [OutputLock(folder, shared=num_shards > 1)]
        if num_shards > 1:
            self._locks.append(OutputLock(folder, f"lock-job-{shard_index}-of-{num_shards}"))

    def acquire(self) -> FolderLocks:
        try:
            for lock in self._locks:
                lock.acquire()
        except BaseException:
            self.release()
            raise
        return self

    def release(self) -> None:
        for lock in reversed(self._locks):
            lock.release()

    def __enter__(self) -> FolderLocks:
        return self.acquire()

    def __exit__(self, *exc) -> None:
        self.release()


def lock_output_folder(out, kind: str, shard_index: int = 0, num_shards: int = 1, option: str = "--out",
                       inputs=(), overwrite: bool = False) -> FolderLocks:
    """Check that ``out`` (given as ``option``) may hold this run's ``kind`` of output and lies outside
    its ``inputs`` (:func:`laptnet_cli.outputs.check_output_folder`), then lock it for this run (see
    :class:`OutputLock`); use as ``with lock_output_folder(out, kind): ...``."""
    from laptnet_cli.outputs import check_output_folder

    out = check_output_folder(out, kind, option, inputs, overwrite)
    check_out_folder(out)
    return FolderLocks(out, shard_index, num_shards)


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Write a file under a temporary name, fsync it, then rename it into place."""
    path.parent.mkdir(parents=True, exist_ok=True)  # an output's folders, checked before the work began
    tmp = _temp_name(path)
    try:
        with open(tmp, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
    _fsync_dir(path.parent)


def npz_bytes(arrays: dict) -> bytes:
    """An ``.npz`` archive (readable by ``numpy.load``) whose bytes depend only on the arrays.

    ``numpy.savez`` stamps each member with the current time; fixed timestamps make a resumed
    run byte-identical to an uninterrupted one.
    """
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        for name, value in arrays.items():
            member = io.BytesIO()
            np.lib.format.write_array(member, np.asanyarray(value), allow_pickle=False)
            info = zipfile.ZipInfo(f"{name}.npy", date_time=(1980, 1, 1, 0, 0, 0))
            info.compress_type = zipfile.ZIP_DEFLATED
            info.external_attr = 0o644 << 16
            zf.writestr(info, member.getvalue())
    return buf.getvalue()


def string_column(values):
    """A pyarrow ``string`` array of ``values`` (str), built from buffers.

    Equal to ``pa.array(values, pa.string())``, which however imports pandas (when installed) on its
    first call, 0.2 s here: most of a writing stage's fixed cost. ``None`` (a null) takes pa.array."""
    import pyarrow as pa

    values = list(values)
    if any(not isinstance(v, str) for v in values):
        return pa.array(values, pa.string())
    encoded = [v.encode("utf-8") for v in values]
    offsets = np.zeros(len(encoded) + 1, dtype=np.int64)
    np.cumsum([len(b) for b in encoded], out=offsets[1:])
    if offsets[-1] >= 2**31:
        raise LaptnetError("a shard's string column exceeds 2 GiB; use a smaller --shard-size")
    data = b"".join(encoded)
    return pa.Array.from_buffers(pa.string(), len(encoded), [None, pa.py_buffer(offsets.astype(np.int32)),
                                                             pa.py_buffer(data)])


def int64_column(values):
    """A pyarrow ``int64`` array of ``values``, built from a buffer (no pandas import, see string_column)."""
    import pyarrow as pa

    data = np.ascontiguousarray(values, dtype="<i8").reshape(-1)
    return pa.Array.from_buffers(pa.int64(), len(data), [None, pa.py_buffer(data.tobytes())])


def fixed_binary_column(rows: np.ndarray):
    """A pyarrow ``binary`` array holding the bytes of each row of ``rows`` (N, ...), built from
    buffers without a row loop, the values' buffer wrapping the array's memory (no copy; the
    pyarrow buffer keeps the array alive). Refuses more than 2 GiB, which ``binary`` (32-bit
    offsets) cannot hold."""
    import pyarrow as pa

    data = np.ascontiguousarray(rows)
    n = len(data)
    width = data.nbytes // n if n else 0
    if data.nbytes >= 2**31:
        raise LaptnetError(f"--shard-size: a shard of {n} rows exceeds 2 GiB in one column; use a smaller --shard-size")
    offsets = np.arange(n + 1, dtype=np.int32) * np.int32(width)
    values = pa.py_buffer(data.reshape(-1).view(np.uint8))
    return pa.Array.from_buffers(pa.binary(), n, [None, pa.py_buffer(offsets), values])


def fixed_binary_values(column, row_bytes: int, path, name: str) -> np.ndarray:
    """uint8 (N, row_bytes) from a ``binary`` column whose values all have ``row_bytes`` bytes
    (the inverse of :func:`fixed_binary_column`), without a row loop; LaptnetError otherwise."""
    import pyarrow as pa

    arr = column.combine_chunks() if isinstance(column, pa.ChunkedArray) else column
    if not (pa.types.is_binary(arr.type) or pa.types.is_large_binary(arr.type)):
        raise LaptnetError(f"{path}: column '{name}' has type {arr.type}, expected binary")
    if arr.null_count:
        raise LaptnetError(f"{path}: column '{name}' holds nulls")
    n = len(arr)
    if n == 0:
        return np.zeros((0, row_bytes), dtype=np.uint8)
    dtype = np.int64 if pa.types.is_large_binary(arr.type) else np.int32
    offsets = np.frombuffer(arr.buffers()[1], dtype=dtype)[arr.offset : arr.offset + n + 1]
    if not np.all(np.diff(offsets) == row_bytes):
        raise LaptnetError(f"{path}: column '{name}' holds values that are not {row_bytes} bytes each")
    data = np.frombuffer(arr.buffers()[2], dtype=np.uint8)
    return data[offsets[0] : offsets[0] + n * row_bytes].reshape(n, row_bytes)


def read_parquet_columns(path, columns):
    """``pyarrow.parquet.read_table(path, columns)`` with a one-line LaptnetError for a missing,
    damaged or foreign shard (pyarrow raises several exception types for those)."""
    import pyarrow.parquet as pq

    try:
        return pq.read_table(path, columns=columns)
    except FileNotFoundError:
        raise LaptnetError(f"{path}: shard listed in the manifest is missing") from None
    except Exception as exc:
        raise LaptnetError(f"{path}: cannot read shard ({type(exc).__name__}: {exc})") from None


def plan_shards(keys, shard_size: int) -> list:
    """Split the ordered unit keys (e.g. sample tokens) into consecutive shards of ``shard_size``."""
    if shard_size < 1:
        raise LaptnetError(f"--shard-size: must be at least 1, got {shard_size}")
    keys = list(keys)
    return [keys[i : i + shard_size] for i in range(0, len(keys), shard_size)]


def check_job_split(shard_index: int, num_shards: int) -> None:
    if num_shards < 1:
        raise LaptnetError(f"--num-shards: must be at least 1, got {num_shards}")
    if not 0 <= shard_index < num_shards:
        raise LaptnetError(f"--shard-index: must be in [0, {num_shards - 1}] for --num-shards {num_shards}, got "
                           f"{shard_index}")


def job_shards(n_shards: int, shard_index: int = 0, num_shards: int = 1) -> list:
    """The shard ids of one job of an array: ``i % num_shards == shard_index``."""
    check_job_split(shard_index, num_shards)
    return [i for i in range(n_shards) if i % num_shards == shard_index]


def check_run_options(workers: int, shard_size: int, shard_index: int, num_shards: int,
                      overwrite: bool = False) -> None:
    """The options every sharded stage takes, checked before anything is read or written."""
    if overwrite and num_shards > 1:
        raise LaptnetError(
            "--overwrite: not allowed with --num-shards > 1 (the jobs would delete each other's shards); "
            "delete the --out folder before starting the array, or choose another --out"
        )
    if workers < 1:
        raise LaptnetError(f"--workers: must be at least 1, got {workers}")
    if shard_size < 1:
        raise LaptnetError(f"--shard-size: must be at least 1, got {shard_size}")
    check_job_split(shard_index, num_shards)


def stage_header(fmt: str, dataset, splits) -> dict:
    """The manifest keys every stage starts with (spec §3, §4): format, versions, dataset, splits."""
    from laptnet_cli import __version__

    return {
        "format": fmt,
        "format_version": 1,
        "tool_version": __version__,
        "dataset": {"dataroot": str(dataset.dataroot), "version": dataset.version},
        "splits": None if splits is None else sorted(set(splits)),  # the order of --split changes nothing
    }


class ShardWriter:
    """Writes the shards of one planned run into ``out_dir``; picklable, so workers can use it."""

    def __init__(self, out_dir, header: dict, extension: str, plan: list, overwrite: bool = False):
        if extension not in (".parquet", ".npz"):
            raise ValueError(f"unsupported shard extension {extension}")
        self.out_dir = Path(out_dir).expanduser().resolve()
        self.header = json.loads(json.dumps(header))  # plain JSON types, as it will be read back
        self.extension = extension
        self.plan = [list(keys) for keys in plan]
        self.header_sha256 = _sha256_json(self.header)
        self.exclusive = True  # False for a job of an array: other jobs may be writing temporaries
        self.wrote_manifest = False
        self._keys_sha256 = [_sha256_json(keys) for keys in self.plan]
        self._prepare(overwrite)

    # -- folder state ----------------------------------------------------------------------
    @property
    def state_dir(self) -> Path:
        return self.out_dir / STATE_DIR

    def shard_name(self, i: int) -> str:
        return f"part-{i:05d}{self.extension}"

    def _owned(self, path: Path) -> bool:
        return owned_name(path.name)

    def _clear(self) -> None:
        """Delete what a run wrote, except the lock files (held by this run, maybe by others)."""
        for path in self.out_dir.iterdir():
            if not self._owned(path):
                continue
            inner = [path] if path.name != STATE_DIR else [p for p in path.iterdir() if not p.name.startswith("lock")]
            for item in inner:
                try:
                    shutil.rmtree(item) if item.is_dir() and not item.is_symlink() else item.unlink()
                except OSError as exc:
                    name = exc.filename if exc.filename and os.path.isabs(str(exc.filename)) else item
                    raise LaptnetError(f"{name}: cannot delete it to replace the run ({exc.strerror or exc})") from None

    def _prepare(self, overwrite: bool) -> None:
        try:
            self._prepare_folder(overwrite)
        except OSError as exc:
            raise LaptnetError(f"{exc.filename or self.out_dir}: cannot write the output folder "
                               f"({exc.strerror or exc})") from None

    def _prepare_folder(self, overwrite: bool) -> None:
        from laptnet_cli.outputs import check_output_folder

        out = self.out_dir
        check_output_folder(out, self.header["format"], overwrite=overwrite)  # never another kind's folder
        check_out_folder(out)
        if out.is_dir():
            header_path = self.state_dir / "header.json"
            old = None
            if header_path.exists():
                try:
                    old = json.loads(header_path.read_text())
                except (json.JSONDecodeError, UnicodeDecodeError, OSError):
                    old = {}  # unreadable: settings unknown, so they count as different
            elif (out / MANIFEST).exists() or any(out.glob("part-*")):
                old = {}
            if old is not None and old != self.header:
                if not overwrite:
                    differ = sorted(k for k in set(old) | set(self.header) if old.get(k) != self.header.get(k))
                    raise LaptnetError(
                        f"{out}: holds a run with other settings (differs in: {', '.join(differ) or 'unknown'}); "
                        "pass --overwrite to replace it or choose another --out"
                    )
                self._clear()
            elif overwrite and (out / MANIFEST).exists():
                self._clear()
        self.state_dir.mkdir(parents=True, exist_ok=True)
        header_path = self.state_dir / "header.json"
        if not header_path.exists():
            atomic_write_bytes(header_path, json.dumps(self.header, indent=1, sort_keys=True).encode())
        self._pending_all = [i for i in range(len(self.plan)) if not self._is_done(i, verify=True)]
        if self._pending_all and (out / MANIFEST).exists():
            (out / MANIFEST).unlink()  # about to change shards: the folder is unfinished again
            _fsync_dir(out)

    def _record_path(self, i: int) -> Path:
        return self.state_dir / f"part-{i:05d}.json"

    def _record(self, i: int) -> dict | None:
        try:
            record = json.loads(self._record_path(i).read_text())
        except (OSError, ValueError):
            return None
        return record if isinstance(record, dict) else None

    def _is_done(self, i: int, verify: bool) -> bool:
        rec = self._record(i)
        shard = self.out_dir / self.shard_name(i)
        if rec is None or not shard.exists():
            return False
        if rec.get("header_sha256") != self.header_sha256 or rec.get("keys_sha256") != self._keys_sha256[i]:
            return False
        if shard.stat().st_size != rec.get("bytes"):
            return False
        return not verify or sha256_file(shard) == rec.get("sha256")

    @property
    def is_complete(self) -> bool:
        """True when the folder already held this finished run: nothing to do."""
        return not self._pending_all and (self.out_dir / MANIFEST).exists()

    @property
    def all_done(self) -> bool:
        """Whether every shard of the plan is finished now, by any job (what :meth:`finalize` needs)."""
        return all(self._is_done(i, verify=False) for i in range(len(self.plan)))

    def pending(self, shard_index: int = 0, num_shards: int = 1) -> list:
        """The shard ids of this job (``i % num_shards == shard_index``) that are not finished."""
        mine = set(job_shards(len(self.plan), shard_index, num_shards))
        return [i for i in self._pending_all if i in mine]

    # -- writing -----------------------------------------------------------------------------
    def redo_skipped(self) -> None:
        """Count shards that a run with ``--on-error skip`` finished without some of their samples
        as pending: a run that may not skip computes them again."""
        skipped = [i for i in range(len(self.plan)) if i not in self._pending_all and (self._record(i) or {}).get(
            "skipped")]
        if skipped:
            self._pending_all = sorted(set(self._pending_all) | set(skipped))
            manifest = self.out_dir / MANIFEST
            if manifest.exists():
                manifest.unlink()
                _fsync_dir(self.out_dir)

    def _commit(self, i: int, tmp: Path, rows: int, skipped=None) -> dict:
        final = self.out_dir / self.shard_name(i)
        with open(tmp, "rb+") as f:
            os.fsync(f.fileno())
        record = {
            "file": final.name,
            "rows": int(rows),
            "sha256": sha256_file(tmp),
            "bytes": tmp.stat().st_size,
            "keys_sha256": self._keys_sha256[i],
            "header_sha256": self.header_sha256,
        }
        if skipped:
            record["skipped"] = [dict(entry) for entry in skipped]
        os.replace(tmp, final)
        _fsync_dir(self.out_dir)
        atomic_write_bytes(self._record_path(i), json.dumps(record).encode())
        return record

    def _check_rows(self, i: int, rows: int) -> None:
        if not 0 <= i < len(self.plan):
            raise ValueError(f"shard {i} is not in the plan")
        if rows < 0:
            raise ValueError("negative row count")

    def write_table(self, i: int, table, skipped=None) -> dict:
        """Write shard ``i`` from a pyarrow Table (zstd-compressed Parquet). ``skipped``: the samples
        of the shard left out (``[{"sample_token", "reason"}]``, ``--on-error skip``), for the manifest."""
        import pyarrow.parquet as pq

        self._check_rows(i, table.num_rows)
        tmp = _temp_name(self.out_dir / self.shard_name(i))
        try:
            pq.write_table(table, tmp, compression="zstd")
            return self._commit(i, tmp, table.num_rows, skipped)
        except OSError as exc:
            raise LaptnetError(f"{self.out_dir / self.shard_name(i)}: cannot write ({exc.strerror or exc})") from None
        finally:
            if tmp.exists():
                tmp.unlink()

    def write_npz(self, i: int, arrays: dict, skipped=None) -> dict:
        """Write shard ``i`` from a dict of equal-length arrays (deterministic .npz)."""
        rows = len(next(iter(arrays.values()))) if arrays else 0
        self._check_rows(i, rows)
        tmp = _temp_name(self.out_dir / self.shard_name(i))
        try:
            tmp.write_bytes(npz_bytes(arrays))
            return self._commit(i, tmp, rows, skipped)
        except OSError as exc:
            raise LaptnetError(f"{self.out_dir / self.shard_name(i)}: cannot write ({exc.strerror or exc})") from None
        finally:
            if tmp.exists():
                tmp.unlink()

    def finalize(self, extra: dict | None = None) -> Path | None:
        """Write ``manifest.json`` atomically if every shard of the plan is done; else return None.
        ``extra``: keys added after ``"shards"`` (figures over all shards, e.g. coverage's ``"reached"``)."""
        records = []
        for i in range(len(self.plan)):
            if not self._is_done(i, verify=False):
                return None
            records.append(self._record(i))
        manifest = dict(self.header)
        manifest["rows"] = sum(r["rows"] for r in records)
        manifest["shards"] = [{"file": r["file"], "rows": r["rows"], "sha256": r["sha256"]} for r in records]
        skipped = [entry for r in records for entry in r.get("skipped") or []]
        if skipped:  # only then: the manifest of a run without errors keeps its exact bytes
            manifest["skipped"] = skipped
        manifest.update(json.loads(json.dumps(extra or {})))  # plain JSON types
        data = (json.dumps(manifest, indent=2) + "\n").encode()
        path = self.out_dir / MANIFEST
        self.wrote_manifest = False
        if not (path.exists() and path.read_bytes() == data):  # a finished folder is left as it is (read-only storage)
            try:
                atomic_write_bytes(path, data)
            except OSError as exc:
                raise LaptnetError(f"{path}: cannot write ({exc.strerror or exc}); the shards are kept, re-run to "
                                   "finish") from None
            self.wrote_manifest = True
        # Alone in the folder (its exclusive lock, or no lock at all): every temporary is stale.
        remove_stale_temporaries(self.out_dir, ".part-*.tmp-*", everything=self.exclusive, min_age=600.0)
        self._pending_all = []
        return path


def read_manifest(out_dir, expected_format: str) -> dict:
    """The manifest of a finished output folder; LaptnetError when missing, malformed or of another kind."""
    path = Path(out_dir) / MANIFEST
    if not Path(out_dir).is_dir():
        raise LaptnetError(f"{out_dir}: no such output folder")
    if not path.exists():
        raise LaptnetError(f"{path}: missing; {out_dir} is not a finished output folder (interrupted run?)")
    try:
        manifest = json.loads(path.read_bytes())
    except json.JSONDecodeError as exc:
        raise LaptnetError(f"{path}: malformed JSON ({exc.msg})") from None
    except (UnicodeDecodeError, OSError) as exc:
        raise LaptnetError(f"{path}: cannot read ({getattr(exc, 'strerror', None) or exc})") from None
    if not isinstance(manifest, dict) or manifest.get("format") != expected_format:
        found = manifest.get("format") if isinstance(manifest, dict) else None
        raise LaptnetError(f"{path}: expected format '{expected_format}', found '{found}'")
    if manifest.get("format_version") != 1:
        raise LaptnetError(f"{path}: unsupported format_version {manifest.get('format_version')} (this tool reads 1)")
    shards = manifest.get("shards")
    if not isinstance(shards, list) or not all(_is_shard_entry(s) for s in shards):
        raise LaptnetError(f"{path}: key 'shards' must list objects with file (a name), rows (a count) and sha256")
    rows = manifest.get("rows")
    if not _is_count(rows) or rows != sum(s["rows"] for s in shards):
        raise LaptnetError(f"{path}: key 'rows' must be the number of rows of all shards, got {rows!r}")
    return manifest


def _is_count(value) -> bool:
    return isinstance(value, int) and not isinstance(value, bool) and value >= 0


def _is_shard_entry(entry) -> bool:
    """``{"file": "part-00000.parquet", "rows": 1000, "sha256": "..."}``."""
    if not (isinstance(entry, dict) and {"file", "rows", "sha256"} <= set(entry)):
        return False
    return isinstance(entry["file"], str) and bool(entry["file"]) and _is_count(entry["rows"]) and isinstance(
        entry["sha256"], str)


def check_shard(out_dir, shard: dict) -> None:
    """One shard entry of a manifest: the file exists and has its recorded sha256 (else LaptnetError)."""
    path = Path(out_dir) / shard["file"]
    if not path.is_file():
        raise LaptnetError(f"{path}: shard listed in the manifest is missing")
    if sha256_file(path) != shard["sha256"]:
        raise LaptnetError(f"{path}: checksum does not match the manifest (corrupt or changed shard)")


def verify_shards(out_dir, manifest: dict) -> None:
    """Check that every shard of the manifest exists and has its recorded sha256."""
    for shard in manifest["shards"]:
        check_shard(out_dir, shard)


def unlisted_shards(out_dir, manifest: dict) -> list:
    """Shard files (``part-*`` at the folder's top) that the manifest does not list, sorted: laptnet's
    readers skip them, but a glob over the folder (DuckDB, pandas) would read them as rows."""
    listed = {shard["file"] for shard in manifest["shards"]}
    return sorted(p for p in Path(out_dir).glob("part-*") if p.name not in listed)


def missing_samples(where, what: str, absent: list, total: int, of: str, advice: str = "", detail: str | None = None):
    """The one refusal of a folder that lacks samples a command needs: ``WHERE: no WHAT for N of the M OF, e.g.
    T; ADVICE`` (``detail`` replaces the ``, e.g. T; ADVICE`` part where there is more to say). Returned, to
    be raised."""
    if detail is None:
        detail = f", e.g. {absent[0]}" + (f"; {advice}" if advice else "")
    return LaptnetError(f"{where}: no {what} for {len(absent)} of the {total} {of}{detail}")


class ShardedReader:
    """The reading side of a finished sharded folder, one vocabulary for every format (gen-gt's and
    eval's :class:`~laptnet_cli.gt.format.GroundTruth`, :class:`~laptnet_cli.depth.format.DepthMaps`,
    :class:`~laptnet_cli.coverage.format.CoverageCounts`)::

        reader = Reader.open(out)      # LaptnetError: unfinished, of another kind or corrupt (verify=False: no sha256)
        reader.out, reader.manifest, reader.tokens   # sample tokens in row order
        reader.get(token)              # the data of one sample; token in reader; len(reader)
        for token, data in reader:     # row order, shard by shard: one shard in memory at a time
            ...
        for tokens, payload in reader.shards():   # the same, a whole decoded shard at a time
            ...
        reader.problems()              # every problem of the folder, one line each (laptnet verify)

    A format says which ``FORMATS`` it reads, ``WHAT`` a sample holds (for messages), and how to read
    shard k: :meth:`_shard_tokens` (the token column only), :meth:`_load` (whole and decoded:
    ``(tokens, payload)``) and :meth:`_row` (one sample's data out of the payload).
    ``rows_per_sample``: rows of a shard per sample (depth: one per camera).
    """

    FORMATS: tuple = ()
    WHAT = "data"

    def __init__(self, out, manifest: dict):
        self.out = Path(out)
        self.manifest = manifest
        self.format = manifest.get("format")
        self.rows_per_sample = 1
        self._tokens = self._index = None
        self._cached = (None, None)  # (shard number, (tokens, payload))

    @classmethod
    def format_name(cls, expected_format: str | None) -> str:
        """``expected_format`` (one of ``FORMATS``), or the reader's first format when None."""
        if expected_format is None:
            return cls.FORMATS[0]
        if expected_format not in cls.FORMATS:
            raise ValueError(f"format name must be one of {', '.join(cls.FORMATS)}, got {expected_format!r}")
        return expected_format

    @classmethod
    def open(cls, out, verify: bool = True, expected_format: str | None = None):
        """Open a finished folder: read the manifest, check its keys and (by default) every shard's sha256."""
        manifest = read_manifest(out, cls.format_name(expected_format))
        reader = cls(out, manifest)
        if verify:
            verify_shards(out, manifest)
        return reader

    # -- what a format provides ---------------------------------------------------------------
    def _shard_tokens(self, k: int) -> list:
        """The sample tokens of shard k, in row order (reading as little of it as possible)."""
        raise NotImplementedError

    def _load(self, k: int) -> tuple:
        """Shard k read whole and decoded: ``(sample tokens, payload)``; LaptnetError if it does not decode."""
        raise NotImplementedError

    def _row(self, payload, r: int):
        """The data of sample r of a shard's payload."""
        raise NotImplementedError

    # -- the vocabulary -----------------------------------------------------------------------
    def _path(self, k: int) -> Path:
        return self.out / self.manifest["shards"][k]["file"]

    def _check_count(self, k: int, tokens: list) -> list:
        rows = self.manifest["shards"][k]["rows"]
        if len(tokens) * self.rows_per_sample != rows:
            raise LaptnetError(f"{self._path(k)}: holds {len(tokens)} samples, the manifest says {rows} rows")
        return tokens

    def _read(self, k: int) -> tuple:
        tokens, payload = self._load(k)
        return self._check_count(k, tokens), payload

    def _shard(self, k: int) -> tuple:
        if self._cached[0] != k:
            self._cached = (None, None)  # the old shard is released before the next is read
            self._cached = (k, self._read(k))
        return self._cached[1]

    def _build_index(self) -> None:
        tokens, index = [], {}
        for k in range(len(self.manifest["shards"])):
            shard_tokens = self._check_count(k, self._shard_tokens(k))
            index.update((token, (k, r)) for r, token in enumerate(shard_tokens))
            tokens.extend(shard_tokens)
        self._tokens, self._index = tokens, index

    def _locate(self, token: str) -> tuple:
        if self._index is None:
            self._build_index()
        try:
            return self._index[token]
        except KeyError:
            raise LaptnetError(f"{self.out}: no {self.WHAT} for sample {token}") from None

    @property
    def tokens(self) -> list:
        """Sample tokens in row order (reads only the token column of each shard, once)."""
        if self._tokens is None:
            self._build_index()
        return list(self._tokens)

    def __len__(self) -> int:
        return int(self.manifest["rows"]) // self.rows_per_sample

    def __contains__(self, token) -> bool:
        if self._index is None:
            self._build_index()
        return token in self._index

    def require(self, tokens, of: str, advice: str = "", what: str | None = None) -> None:
        """A one-line LaptnetError naming the manifest unless the folder holds every one of ``tokens``
        (:func:`missing_samples`; ``of`` says what they are, e.g. "samples of split 'val'")."""
        absent = [t for t in tokens if t not in self]
        if absent:
            raise missing_samples(self.out / MANIFEST, what or self.WHAT, absent, len(tokens), of, advice)

    def get(self, token: str):
        """The data of one sample; its shard is read whole and kept until another is needed."""
        k, r = self._locate(token)
        return self._row(self._shard(k)[1], r)

    def __iter__(self):
        """``(token, data)`` of every sample in row order, one shard in memory at a time."""
        for tokens, payload in self.shards():
            for r, token in enumerate(tokens):
                yield token, self._row(payload, r)

    def shards(self):
        """``(sample tokens, payload)`` of every shard in order, read whole and decoded by the format
        (:meth:`_load`), one in memory at a time: for a pass that takes many rows of a shard at once."""
        for k in range(len(self.manifest["shards"])):
            yield self._read(k)

    def problems(self) -> list:
        """Every problem of the folder, one line each naming its file (empty: whole). Every listed
        shard exists, has its sha256, decodes whole and holds the rows the manifest says; no
        ``part-*`` file is left out of the manifest; no sample is in two rows. (The manifest's own
        keys were checked by :meth:`open`.)"""
        problems, seen = [], []
        for k, shard in enumerate(self.manifest["shards"]):
            try:
                check_shard(self.out, shard)
                seen += self._read(k)[0]
            except LaptnetError as exc:
                problems.append(str(exc))
        where = self.out / MANIFEST
        for path in unlisted_shards(self.out, self.manifest):
            problems.append(f"{path}: shard file not listed in {where} (a glob over the folder would read it as "
                            "rows); remove it, or write the folder again")
        if len(set(seen)) != len(seen):
            problems.append(f"{where}: some samples appear in more than one row")
        return problems


# --- live writers (laptnet verify) ---------------------------------------------------------------------
#: What the line of an output in progress says after its path (:func:`being_written`).
LIVE_MARK = ": being written by pid"


def live_writers(folder) -> list:
    """The pids of the live processes holding a lock of ``folder`` (``.laptnet/lock``, and in a job
    array ``.laptnet/lock-job-I-of-N``, :class:`OutputLock`), from the pid each exclusive lock file holds.
    A lock counts as held when the kernel lists it (``/proc/locks``); where that table cannot be read, when
    the pid it names is alive. A lock file left by a process that ended (it is never deleted) names no
    writer."""
    state = Path(folder) / STATE_DIR
    try:
        locks = sorted(p for p in state.iterdir() if p.name.startswith("lock") and p.is_file())
    except OSError:
        return []
    if not locks:
        return []
    table = _kernel_locks()
    pids = []
    for lock in locks:
        try:
            inode = lock.stat().st_ino
            text = lock.read_text(errors="replace").strip()
        except OSError:
            continue
        written = int(text) if text.isdigit() else None
        if table is not None:
            holders = table.get(inode, [])
            if not holders:
                continue
            pid = written if written in holders else holders[0]
        else:
            if written is None or not pid_alive(written):
                continue
            pid = written
        if pid not in pids:
            pids.append(pid)
    return pids


def _kernel_locks() -> dict | None:
    """``{inode: [pid, ...]}`` of the FLOCK locks the kernel lists (Linux ``/proc/locks``); None when
    that table cannot be read (another system)."""
    try:
        text = Path("/proc/locks").read_text()
    except OSError:
        return None
    table = {}
    for line in text.splitlines():
        fields = line.split()
        # "1: FLOCK  ADVISORY  WRITE 27157 fe:00:2146321 0 EOF" ("->" marks a waiter: not a holder)
        if len(fields) < 6 or fields[1] != "FLOCK" or "->" in fields[:2]:
            continue
        try:
            pid, inode = int(fields[4]), int(fields[5].rsplit(":", 1)[1])
        except (ValueError, IndexError):
            continue
        table.setdefault(inode, []).append(pid)
    return table


def being_written(out, pids: list, progress: str) -> str:
    """The one line ``laptnet verify`` says of an output that live ``pids`` are writing (not a fault)."""
    who = ", ".join(str(p) for p in pids)
    return (f"{out}{LIVE_MARK}{'s' if len(pids) > 1 else ''} {who} ({progress}); not checked: run laptnet "
            "verify again when it has ended")


def is_live(line: str) -> bool:
    """A line of :func:`being_written` (a part in progress, not a fault)."""
    return LIVE_MARK in line


def shard_progress(out) -> str:
    """What a sharded run in progress has done so far, from its state folder: its format, shards recorded."""
    state = Path(out) / STATE_DIR
    try:
        header = json.loads((state / "header.json").read_text())
    except (OSError, ValueError, UnicodeDecodeError):
        header = None
    fmt = header.get("format") if isinstance(header, dict) else None
    done = len(list(state.glob("part-*.json")))
    return f"{fmt or 'sharded output'}, {done} shard(s) recorded done so far"


def is_unfinished(out) -> bool:
    """A sharded folder that a run began (its state header) and did not finish (no manifest)."""
    out = Path(out)
    return (out / STATE_DIR / "header.json").exists() and not (out / MANIFEST).exists()


def unfinished_problems(out) -> list:
    """The one problem of an unfinished sharded folder: its manifest is missing, and how far it got."""
    out = Path(out)
    records = sorted((out / STATE_DIR).glob("part-*.json"))
    shards = sorted(out.glob("part-*"))
    return [f"{out / MANIFEST}: missing; the folder is unfinished ({len(records)} shard(s) recorded done, "
            f"{len(shards)} shard file(s)); run the same command again to finish it"]
