"""What every long stage shares at run time: progress, dataset loading, worker pools, and the one
runner of the sharded stages (gen-gt, precompute-depth, and what comes after them).

A sharded stage (:class:`ShardedStage`) says what one sample gives (``compute``, in a worker),
how a shard is written from its samples' results (``write_shard``, in the parent, in shard
order) and what its summary adds; :func:`run_sharded_stage` does the rest, once for all of them:
the shared options, loading, sample selection, the shard plan and its resume state, the work
over samples (a process pool or in-process), progress, the manifest, the summary. So
"samples/s" and "kept" mean one thing everywhere:

- ``samples_per_second``: samples computed in this run / seconds from the first sample started
  to the last shard written (loading and the manifest excluded; load time is its own number);
- ``kept``: samples of this job in shards that an earlier run finished (and whose checksums
  match); ``computed``: the samples of this job's other shards.
"""

from __future__ import annotations

import gc
import importlib
import multiprocessing as mp
import os
import signal
import sys
import threading
import time
from concurrent.futures.process import BrokenProcessPool
from contextlib import contextmanager
from dataclasses import dataclass

from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

from laptnet_cli.errors import LaptnetError


def progress_bar(label: str, console, enabled: bool = True) -> Progress:
    """A rich bar ``label ━━━ done/total <rate> elapsed remaining``; tasks carry a ``rate`` field.

    Shown on a terminal only: redirected to a file, rich would print just the last frame, which
    adds nothing to the summary and would stand before an error line.
    """
    from rich.console import Console

    console = console or Console()
    return Progress(
        TextColumn(f"[bold]{label}[/bold]"), BarColumn(), MofNCompleteColumn(), TextColumn("{task.fields[rate]}"),
        TimeElapsedColumn(), TimeRemainingColumn(),
        console=console, disable=not (enabled and console.is_terminal), transient=False,
    )


def print_whole(console, renderable) -> None:
    """Print a table a person reads, whole. In a terminal rich fits it to the terminal's width; elsewhere
    (a scheduler's log, ``| tee``, CI) rich would cut it to 80 columns (``pointp…``, ``nig…``), so there it
    is printed at its own natural width, however wide."""
    if console.is_terminal:
        console.print(renderable)
        return
    from rich.measure import Measurement

    natural = Measurement.get(console, console.options.update_width(1 << 14), renderable).maximum
    before = console._width  # None: rich's own guess (COLUMNS, else 80); set back below
    console.width = max(console.width, natural)
    try:
        console.print(renderable)
    finally:
        console._width = before


def default_workers(requested=None) -> int:
    """``requested``, or the cores this process may run on (a cluster job's allocation, not the
    whole node: ``sched_getaffinity``), at most 8."""
    if requested is not None:
        return requested
    try:
        cores = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        cores = os.cpu_count() or 1
    return max(1, min(8, cores))


def worker_context():
    """Fork where the platform has it (workers inherit the loaded dataset and maps), else spawn."""
    return mp.get_context("fork" if "fork" in mp.get_all_start_methods() else "spawn")


@contextmanager
def process_pool(workers: int, initializer, initargs):
    """A process pool on :func:`worker_context`, its queued work cancelled on the way out.

    ``concurrent.futures`` rather than ``multiprocessing.Pool``: a worker that dies (kill -9, the
    out-of-memory killer) breaks the pool with ``BrokenProcessPool`` instead of hanging it forever;
    and an error or Ctrl-C in the parent does not wait for the rest of the queue to be computed.
    """
    from concurrent.futures import ProcessPoolExecutor

    # Objects alive now (the dataset index, maps) move to a generation the cyclic GC never scans,
    # so forked workers do not copy their pages just by collecting.
    gc.freeze()
    pool = ProcessPoolExecutor(
        max_workers=workers, mp_context=worker_context(), initializer=_start_worker,
        initargs=(initializer, initargs, os.getpid()),
    )
    try:
        yield pool
    finally:
        pool.shutdown(wait=True, cancel_futures=True)
        gc.unfreeze()


def worker_dataset(inherited, dataroot, version: str):
    """In a worker: the dataset inherited through fork when it is the one asked for, else a fresh
    load (spawn platforms, where nothing is inherited)."""
    from laptnet_cli.nuscenes import NuScenesDataset

    if inherited is not None and str(inherited.dataroot) == str(dataroot) and inherited.version == version:
        return inherited
    return NuScenesDataset(dataroot, version)


def _start_worker(initializer, initargs, parent: int) -> None:
    """Workers ignore Ctrl-C: the parent gets it, cancels the queue and reports once. They die
    with the parent (:func:`die_with_parent`)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    die_with_parent(parent)
    initializer(*initargs)


#: PR_SET_PDEATHSIG of <linux/prctl.h>.
_PR_SET_PDEATHSIG = 1


def die_with_parent(parent: int) -> None:
    """Make this worker process end when ``parent`` does, however it ends (kill -9 included).

    Why: a worker that outlives a killed command goes on using CPU and memory and holds the
    command's stdout open, so ``laptnet ... | tee log`` never returns. On Linux the kernel sends the
    worker SIGKILL when its parent dies (``prctl(PR_SET_PDEATHSIG)``); elsewhere, and as a fallback,
    a daemon thread checks once a second whether the parent changed (a reparented orphan).
    """
    if sys.platform.startswith("linux"):
        try:
            import ctypes

            ctypes.CDLL(None, use_errno=True).prctl(_PR_SET_PDEATHSIG, int(signal.SIGKILL), 0, 0, 0)
        except (OSError, AttributeError):
            pass
    if os.getppid() != parent:  # the parent died before the line above ran
        os._exit(1)
    threading.Thread(target=_watch_parent, args=(parent,), name="laptnet-parent-watch", daemon=True).start()


def _watch_parent(parent: int) -> None:
    while True:
        time.sleep(1.0)
        if os.getppid() != parent:
            os._exit(1)


def loader_worker_init(parent: int, worker_id: int) -> None:
    """``worker_init_fn`` of the torch DataLoaders: loader workers die with the command too, and
    decode with one cv2 thread each (cv2's default pool, one thread per core in every worker,
    competes with the training process's own threads for the same cores)."""
    import cv2

    cv2.setNumThreads(1)
    die_with_parent(parent)


def worker_died(out) -> str:
    """The message for a broken pool; finished shards are kept, so the fix is a re-run."""
    return (f"{out}: a worker process died (killed, or out of memory?); finished shards are kept: run the same "
            "command again to resume")


def load_dataset(dataroot, version: str, console, enabled: bool = True):
    """Load a dataset under a transient status line naming the table being parsed (v1.0-trainval
    takes ~30 s the first time); ``dataset.load_seconds`` and ``from_cache`` say how it went."""
    from laptnet_cli.nuscenes import NuScenesDataset

    if not enabled:
        return NuScenesDataset(dataroot, version)
    with console.status(f"loading {version}") as status:
        def on_table(name: str, nbytes: int) -> None:
            status.update(f"loading {version}: parsing {name}.json ({nbytes / 1e6:.1f} MB)")

        return NuScenesDataset(dataroot, version, on_table=on_table)


def describe_load(dataset) -> str:
    """``'loaded in 27.6 s'`` or ``'loaded from the index cache in 0.8 s'``, for summaries."""
    how = " from the index cache" if dataset.from_cache else ""
    return f"dataset loaded{how} in {dataset.load_seconds:.1f} s"


# --- progress over tasks, in a pool or in-process -----------------------------------------------
class Meter:
    """Counts finished tasks on a progress bar; ``rate`` is tasks per second since it started."""

    def __init__(self, bar: Progress, task, total: int):
        self._bar, self._task, self.total = bar, task, total
        self.done = 0
        self._t0 = time.perf_counter()
        self._t1 = None

    @property
    def seconds(self) -> float:
        """Since the first task started; frozen by :meth:`stop`."""
        return (self._t1 if self._t1 is not None else time.perf_counter()) - self._t0

    @property
    def rate(self) -> float:
        return self.done / self.seconds if self.done else 0.0

    def advance(self, n: int = 1) -> None:
        self.done += n
        self._bar.update(self._task, completed=self.done, rate=f"{self.rate:.1f} samples/s")

    def stop(self) -> None:
        if self._t1 is None:
            self._t1 = time.perf_counter()


@contextmanager
def task_meter(label: str, total: int, console, enabled: bool = True):
    """A :func:`progress_bar` with one task of ``total`` steps, as a :class:`Meter`."""
    with progress_bar(label, console, enabled) as bar:
        meter = Meter(bar, bar.add_task(label, total=total, rate=""), total)
        try:
            yield meter
        finally:
            meter.stop()


#: glibc malloc settings of the sharded stages (mallopt parameters M_MMAP_THRESHOLD, M_TRIM_THRESHOLD).
MMAP_THRESHOLD = 32 << 20  # glibc's largest: blocks below it come from the heap, not from a fresh mmap
TRIM_THRESHOLD = 128 << 20  # freed heap kept up to this much instead of going back to the kernel


def keep_freed_memory(trim_threshold: int = TRIM_THRESHOLD) -> bool:
    """Let glibc's malloc reuse freed memory for the large numpy temporaries of a per-sample loop.

    By default glibc serves blocks of 128 KiB and more (a sweep's coordinates, a batch of grids)
    with a fresh ``mmap`` and unmaps them when freed, or trims them off the heap; each sample then
    page-faults its temporaries in again, zero-filled by the kernel: 0.8 of 2.3 ms per sample of
    precompute-depth here (bench/bench_preprocess.py). With these thresholds they come from the heap
    and stay mapped: the process keeps up to ``trim_threshold`` of freed memory (training keeps more:
    laptnet_cli.device.keep_step_memory). Process-wide;
    returns False (and changes nothing) where the C library has no ``mallopt`` (macOS, ...).
    """
    import ctypes

    try:
        mallopt = ctypes.CDLL(None).mallopt
    except (OSError, AttributeError, TypeError):  # TypeError: no CDLL(None) on Windows
        return False
    m_trim_threshold, m_mmap_threshold = -1, -3  # <malloc.h>
    return bool(mallopt(m_mmap_threshold, MMAP_THRESHOLD)) and bool(mallopt(m_trim_threshold, int(trim_threshold)))


def chunk_size(tasks: int, workers: int) -> int:
    """Tasks per pool message: a few chunks per worker, at most 16 tasks each."""
    return max(1, min(16, tasks // (4 * workers)))


def pooled_map(work, tasks, workers: int, initializer=None, initargs=(), reset=None, chunksize: int = 1):
    """``work(task)`` of every task, yielded in task order.

    In-process when ``workers == 1`` or there is at most one task (``initializer(*initargs)``
    first, ``reset()`` at the end); else in a :func:`process_pool` of ``min(workers, tasks)``
    processes set up by ``initializer``. A worker that dies raises ``BrokenProcessPool``.
    """
    tasks = list(tasks)
    if workers == 1 or len(tasks) <= 1:
        if initializer is not None:
            initializer(*initargs)
        try:
            for task in tasks:
                yield work(task)
        finally:
            if reset is not None:
                reset()
        return
    with process_pool(min(workers, len(tasks)), initializer or _no_setup, initargs) as pool:
        yield from pool.map(work, tasks, chunksize=chunksize)


def _no_setup(*_args) -> None:
    pass


# --- the sharded-stage runner ----------------------------------------------------------------------
class ShardedStage:
    """What one sharded stage supplies to :func:`run_sharded_stage` (subclass and fill in).

    An instance reaches the worker processes (inherited through fork, pickled with spawn), so it
    holds settings only: no dataset, no console. Parent-side counters set up in :meth:`prepare`
    stay in the parent's copy.
    """

    #: Progress-bar label, the shards' file extension, and the output's format (its kind, spec §8).
    label = "stage"
    extension = ".parquet"
    kind = "laptnet-stage"
    #: The stage's inputs besides ``--dataroot``, as ``(option, path)`` pairs: ``--out`` may not be,
    #: hold or lie inside any of them (the write rule, :func:`laptnet_cli.outputs.check_output_folder`).
    inputs: tuple = ()

    def select(self, dataset, splits) -> list:
        """The samples to run on, in shard order (default: those of ``splits``, in dataset order)."""
        return dataset.selected_samples(splits)

    def prepare(self, dataset, samples, splits) -> dict:
        """Check the inputs (before anything is written) and return the manifest header."""
        raise NotImplementedError

    #: Samples per :meth:`compute_batch` call: a stage whose per-call cost is mostly fixed
    #: (many small numpy calls) pays it once per batch. Results do not depend on it.
    batch = 1

    def compute(self, dataset, token: str):
        """The result of one sample (runs in a worker); must be picklable."""
        raise NotImplementedError

    def compute_batch(self, dataset, tokens: list) -> list:
        """The results of consecutive samples, in order (default: :meth:`compute` of each)."""
        return [self.compute(dataset, token) for token in tokens]

    def write_shard(self, writer, i: int, tokens: list, results: list, skipped=None) -> None:
        """Write shard ``i`` from the results of its samples, in plan order (runs in the parent).
        ``skipped``: samples of the shard left out under ``--on-error skip`` (``tokens`` lacks them),
        to pass on to the writer."""
        raise NotImplementedError

    def count(self, result) -> None:
        """Parent side: add a computed sample's result to the summary's statistics."""

    def count_kept(self, writer, i: int) -> None:
        """Parent side: add a shard kept from an earlier run to the statistics (read it if needed)."""

    def manifest_extra(self, writer) -> dict | None:
        """Parent side, once every shard of the plan is finished (by this job or others of an array):
        keys the manifest adds after ``"shards"``, figures over all shards (read those this job did
        not compute from their files); default none."""
        return None

    def summary(self, run: dict) -> dict:
        """The stage's own summary entries (``run``: the common ones)."""
        return {}

    def print_details(self, summary: dict, console) -> None:
        """The stage's own lines of the printed summary (after the common line)."""


#: A stage worker's state: the stage and its dataset (inherited through fork, or loaded).
_STAGE: dict = {}

ON_ERROR = ("stop", "skip")


def check_on_error(value: str, option: str = "--on-error") -> str:
    if value not in ON_ERROR:
        raise LaptnetError(f"{option}: '{value}' is not 'stop' or 'skip'")
    return value


class Skipped:
    """The result of a sample left out under ``--on-error skip``: its token and the reason."""

    def __init__(self, token: str, reason: str):
        self.token, self.reason = token, reason

    def entry(self) -> dict:
        return {"sample_token": self.token, "reason": self.reason}


def _init_stage_worker(stage: ShardedStage, dataroot, version: str, on_error: str = "stop") -> None:
    keep_freed_memory()  # spawned workers start with glibc's defaults (forked ones inherit the parent's)
    _STAGE.update(stage=stage, dataset=worker_dataset(_STAGE.get("dataset"), dataroot, version), on_error=on_error)


def _compute_sample(token: str):
    if _STAGE.get("on_error") != "skip":
        return _STAGE["stage"].compute(_STAGE["dataset"], token)
    try:
        return _STAGE["stage"].compute(_STAGE["dataset"], token)
    except LaptnetError as exc:  # a data error of this sample: recorded, and the run goes on
        return Skipped(token, str(exc))


def _compute_batch(tokens: list) -> list:
    """:meth:`ShardedStage.compute_batch`; under ``--on-error skip`` a batch that fails is redone
    sample by sample, so that only the bad samples are skipped."""
    stage, dataset = _STAGE["stage"], _STAGE["dataset"]
    if len(tokens) == 1:
        return [_compute_sample(tokens[0])]
    if _STAGE.get("on_error") != "skip":
        return stage.compute_batch(dataset, tokens)
    try:
        return stage.compute_batch(dataset, tokens)
    except LaptnetError:
        return [_compute_sample(token) for token in tokens]


def _flatten(batches):
    for batch in batches:
        yield from batch


@dataclass(frozen=True)
class RunOptions:
    """The run options every sharded stage takes (gen-gt, precompute-depth, coverage), one meaning and one
    default each, written here once: processes, samples per shard, this job's index in an array of
    ``num_shards`` jobs, ``--overwrite``, progress output and where it goes, ``--on-error``. A stage's function
    takes them as keywords (``**run``) and gives them on whole to :func:`run_sharded_stage`."""

    workers: int = 1
    shard_size: int = 1000
    shard_index: int = 0
    num_shards: int = 1
    overwrite: bool = False
    progress: bool = True
    console: object = None
    on_error: str = "stop"

    def check(self) -> RunOptions:
        """Refuse bad values (one-line LaptnetError naming the option) before anything is read or written."""
        from laptnet_cli.shards import check_run_options

        check_run_options(self.workers, self.shard_size, self.shard_index, self.num_shards, self.overwrite)
        check_on_error(self.on_error)
        return self


def run_sharded_stage(stage: ShardedStage, dataroot, version: str, out, *, splits=None,
                      run: RunOptions = RunOptions()) -> dict:
    """Run a sharded stage over the selected samples of a dataset into ``out`` (spec §3, §4).

    Shards of this job (``i % num_shards == shard_index``) that an earlier run finished are kept;
    the others are computed, sample by sample over ``workers`` processes, and written in shard
    order as soon as their samples are done, so the bytes do not depend on ``workers``. The
    manifest is written when every shard of the plan exists. The folder is locked while this
    runs (:func:`laptnet_cli.shards.lock_output_folder`). ``on_error="skip"``: a sample whose
    ``compute`` raises LaptnetError is left out and recorded (manifest ``skipped``, summary).
    Returns the summary dict. ``run``: :class:`RunOptions`.
    """
    from laptnet_cli.outputs import check_output_folder
    from laptnet_cli.shards import lock_output_folder

    run.check()
    workers, shard_size, shard_index, num_shards = run.workers, run.shard_size, run.shard_index, run.num_shards
    overwrite, progress, console, on_error = run.overwrite, run.progress, run.console, run.on_error
    inputs = (("--dataroot", dataroot),) + tuple(stage.inputs)
    check_output_folder(out, stage.kind, "--out", inputs, overwrite)  # before the tables are read
    start = time.perf_counter()
    from rich.console import Console

    console = console or Console(stderr=True)
    keep_freed_memory()
    dataset = load_dataset(dataroot, version, console, progress)
    samples = stage.select(dataset, splits)
    header = stage.prepare(dataset, samples, splits)
    if header["format"] != stage.kind:
        raise ValueError(f"{stage.label}: header format {header['format']} is not the stage's kind {stage.kind}")
    with lock_output_folder(out, stage.kind, shard_index, num_shards, inputs=inputs, overwrite=overwrite):
        return _run_locked(stage, dataset, samples, header, out, start, workers, shard_size, shard_index, num_shards,
                           overwrite, progress, console, on_error)


def _run_locked(stage, dataset, samples, header, out, start, workers, shard_size, shard_index, num_shards, overwrite,
                progress, console, on_error) -> dict:
    from laptnet_cli.shards import ShardWriter, job_shards, plan_shards

    plan = plan_shards([s.token for s in samples], shard_size)
    writer = ShardWriter(out, header, stage.extension, plan, overwrite=overwrite)
    writer.exclusive = num_shards == 1
    if on_error == "stop":
        writer.redo_skipped()
    pending = writer.pending(shard_index, num_shards)
    mine = job_shards(len(plan), shard_index, num_shards)
    kept = sorted(set(mine) - set(pending))
    for i in kept:
        stage.count_kept(writer, i)
    todo = [token for i in pending for token in plan[i]]
    if stage.extension == ".parquet":
        importlib.import_module("pyarrow.parquet")  # imported once, before the clock and before workers fork

    _STAGE["dataset"] = dataset  # used in-process, inherited by forked workers; spawned ones reload it
    skipped = []
    try:
        with task_meter(stage.label, len(todo), console, progress) as meter:
            setup = (stage, str(dataset.dataroot), dataset.version, on_error)
            # batches of up to stage.batch samples, but a few batches per worker even on a small job
            size = max(1, min(int(stage.batch), len(todo) // (4 * workers)))
            batches = [todo[k:k + size] for k in range(0, len(todo), size)]
            batch_results = pooled_map(_compute_batch, batches, workers, _init_stage_worker, setup,
                                       chunksize=chunk_size(len(batches), workers))
            results = _flatten(batch_results)
            try:
                for i in pending:
                    shard_results, tokens, shard_skipped = [], [], []
                    for token in plan[i]:
                        result = next(results)
                        meter.advance()
                        if isinstance(result, Skipped):
                            shard_skipped.append(result.entry())
                            continue
                        stage.count(result)
                        shard_results.append(result)
                        tokens.append(token)
                    if shard_skipped:
                        stage.write_shard(writer, i, tokens, shard_results, skipped=shard_skipped)
                    else:
                        stage.write_shard(writer, i, tokens, shard_results)
                    skipped += shard_skipped
            finally:
                results.close()
                batch_results.close()
    except BrokenProcessPool:
        raise LaptnetError(worker_died(writer.out_dir)) from None
    finally:
        _STAGE.clear()
    # The manifest when every shard is finished. Checked before the extra keys are computed: a job of
    # an array that saw another's shard missing writes no manifest (that job writes it, with figures
    # over all shards), never one whose figures miss a shard finished in between.
    manifest = writer.finalize(stage.manifest_extra(writer)) if writer.all_done else None
    summary = {
        "samples": len(samples),
        "job_samples": sum(len(plan[i]) for i in mine),
        "computed": len(todo),
        "kept": sum(len(plan[i]) for i in kept),
        "shards": len(plan),
        "shards_written": len(pending),
        "shards_kept": len(kept),
        "num_shards": num_shards,
        "seconds": time.perf_counter() - start,
        "compute_seconds": meter.seconds,
        "samples_per_second": meter.rate,
        "load_seconds": dataset.load_seconds,
        "load": describe_load(dataset),
        "manifest": str(manifest) if manifest else None,
        "wrote_manifest": bool(manifest) and writer.wrote_manifest,
        "out": str(writer.out_dir),
        "skipped": skipped,
    }
    summary["computed"] -= len(skipped)
    summary.update(stage.summary(summary))
    if progress:
        print_run_summary(summary, console)
        stage.print_details(summary, console)
        print_skipped(skipped, console)
        print_manifest_state(summary, console)
    return summary


def print_skipped(skipped: list, console, where: str = "manifest.json") -> None:
    """One line per skipped sample (the first ten), after a count; nothing when none was."""
    if not skipped:
        return
    console.print(f"skipped {len(skipped)} sample(s) after data errors (--on-error skip; listed in {where} under "
                  "'skipped'):")
    for entry in skipped[:10]:
        console.print(f"  {entry['sample_token']}: {entry['reason']}", markup=False, highlight=False)
    if len(skipped) > 10:
        console.print(f"  ... and {len(skipped) - 10} more")


def print_run_summary(summary: dict, console) -> None:
    """The common first line: samples, shards, computed and kept, rate, time."""
    job = f", {summary['job_samples']} in this job" if summary["num_shards"] > 1 else ""
    console.print(
        f"{summary['samples']} samples in {summary['shards']} shard(s){job}: {summary['computed']} computed "
        f"({summary['shards_written']} shard(s) written, {summary['samples_per_second']:.1f} samples/s), "
        f"{summary['kept']} kept from an earlier run ({summary['shards_kept']} shard(s)); "
        f"{summary['seconds']:.1f} s in all ({summary['load']})"
    )


def print_manifest_state(summary: dict, console) -> None:
    if summary["manifest"] and not summary.get("wrote_manifest", True):
        console.print(f"{summary['out']}: already finished ({summary['manifest']} is up to date); nothing to do")
    elif summary["manifest"]:
        console.print(f"wrote {summary['manifest']}")
    else:
        console.print(f"{summary['out']}: shards of other jobs are still missing; the last job to finish writes "
                      "manifest.json")
