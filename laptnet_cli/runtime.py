"""What every long stage shares at run time: progress bars, dataset loading, worker processes."""

from __future__ import annotations

import gc
import multiprocessing as mp
import os
import signal
from contextlib import contextmanager

from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn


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
        max_workers=workers, mp_context=worker_context(), initializer=_start_worker, initargs=(initializer, initargs)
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


def _start_worker(initializer, initargs) -> None:
    """Workers ignore Ctrl-C: the parent gets it, cancels the queue and reports once."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    initializer(*initargs)


def worker_died(out) -> str:
    """The message for a broken pool; finished shards are kept, so the fix is a re-run."""
    return f"{out}: a worker process died (killed, or out of memory?); finished shards are kept: run the same command again to resume"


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
