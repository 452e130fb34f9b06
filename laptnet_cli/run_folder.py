"""A training run folder (spec §7, docs/train.md): the one place that names its files.

Shape of a run folder::

    RUN/config.json       the resolved TrainConfig and the inputs (written at the start)
    RUN/metrics.jsonl     one line per checkpoint (step, epoch, loss, IoU per class, samples/s) and,
                          between them, one per --log-every steps (step, epoch, loss, samples/s: no "iou")
    RUN/last.pt           the latest checkpoint (spec §7), written atomically
    RUN/best.pt           the checkpoint of the best mean validation IoU so far
    RUN/step-000500.pt    only with --save-every: the checkpoint of that step, kept (as last.pt)
    RUN/skipped.jsonl     only with --on-error skip and a sample that failed to load: one line per skip
    RUN/metrics.png       the training curves (``laptnet viz --run RUN``, the demo)
    RUN/tb/               only with --tensorboard: TensorBoard event files (loss, lr, samples/s, val IoU, pictures)
    RUN/distributed.json  only under torchrun: a sha256 of every rank's final weights
    RUN/.laptnet/lock     held (flock) by the run writing the folder
    RUN/.laptnet/kind.json  the folder's kind, ``laptnet-run`` (spec §8)

Train writes it (:mod:`laptnet_cli.train.stage`, :mod:`laptnet_cli.train.loop`); verify, viz and
the demo read it, all through :class:`RunFolder`.
"""

from __future__ import annotations

import json
import os
import re
from collections.abc import Callable
from pathlib import Path

from laptnet_cli.errors import LaptnetError
from laptnet_cli.outputs import KIND_FILE, RUN_KIND, STATE_DIR  # RUN_KIND: the marker in RUN/.laptnet/kind.json


class RunFolder:
    """The files of one training run folder, and what can be read from or checked of them."""

    CONFIG = "config.json"
    METRICS = "metrics.jsonl"
    LAST = "last.pt"
    BEST = "best.pt"
    SKIPPED = "skipped.jsonl"
    METRICS_PNG = "metrics.png"
    DISTRIBUTED = "distributed.json"
    LOCK = "lock"
    STEP_NAME = re.compile(r"step-(\d{6,})\.pt")

    def __init__(self, path):
        self.path = Path(path)

    def __repr__(self) -> str:
        return f"RunFolder({str(self.path)!r})"

    def __str__(self) -> str:
        return str(self.path)

    # --- names ------------------------------------------------------------------------------------
    @property
    def tb(self) -> Path:
        """RUN/tb/: the TensorBoard event files of --tensorboard."""
        return self.path / "tb"

    @property
    def config(self) -> Path:
        return self.path / self.CONFIG

    @property
    def metrics(self) -> Path:
        return self.path / self.METRICS

    @property
    def last(self) -> Path:
        return self.path / self.LAST

    @property
    def best(self) -> Path:
        return self.path / self.BEST

    def step_checkpoint(self, step: int) -> Path:
        """RUN/step-000500.pt: the checkpoint of ``step`` that --save-every keeps."""
        return self.path / f"step-{int(step):06d}.pt"

    def step_checkpoints(self) -> list:
        """``[(step, path)]`` of the kept step checkpoints, by step."""
        if not self.path.is_dir():
            return []
        found = ((self.STEP_NAME.fullmatch(p.name), p) for p in self.path.iterdir())
        return sorted((int(m.group(1)), p) for m, p in found if m)

    @property
    def skipped(self) -> Path:
        return self.path / self.SKIPPED

    @property
    def metrics_png(self) -> Path:
        return self.path / self.METRICS_PNG

    @property
    def distributed(self) -> Path:
        return self.path / self.DISTRIBUTED

    @property
    def lock(self) -> Path:
        return self.path / STATE_DIR / self.LOCK

    @property
    def kind_file(self) -> Path:
        return self.path / STATE_DIR / KIND_FILE

    #: The names of the run's own layout (the files above, the step checkpoints, .laptnet/, torn
    #: temporaries): what an eval report or viz's pictures inside the folder may never be (spec §8).
    LAYOUT = (CONFIG, METRICS, LAST, BEST, SKIPPED, METRICS_PNG, DISTRIBUTED, STATE_DIR)
    TEMPORARY = re.compile(r"\..*\.tmp-.*")

    @classmethod
    def own_name(cls, name: str) -> bool:
        """Whether ``name`` (one entry of the folder) is a name of the run's own layout."""
        return name in cls.LAYOUT or bool(cls.STEP_NAME.fullmatch(name) or cls.TEMPORARY.fullmatch(name))

    # --- what it holds ----------------------------------------------------------------------------
    def holds_run(self) -> bool:
        """A run has written here (a checkpoint or a metrics line): train refuses it without
        --resume or --overwrite."""
        return self.path.is_dir() and (self.last.exists() or self.metrics.exists())

    def looks_like_run(self) -> bool:
        """Any of the files a run writes first (what ``laptnet verify`` takes for a run folder)."""
        return any(p.exists() for p in (self.config, self.last, self.metrics))

    def metrics_lines(self, tolerate_torn_last: bool = True, warn: Callable[[str], None] | None = None) -> list:
        """The lines of RUN/metrics.jsonl (:func:`step_lines`); LaptnetError when it is missing or a line is
        not a JSON line of a step, except (``tolerate_torn_last``) a torn last line, which a run killed
        mid-write leaves (--resume drops it too): it is left out, and said to ``warn``."""
        path = self.metrics
        if not path.exists():
            raise LaptnetError(f"{path}: missing; is {self.path} a training run folder?")
        lines, bad = step_lines(path)
        for n, reason, last in bad:
            if not (last and tolerate_torn_last and reason == NOT_JSON):
                raise LaptnetError(f"{path}: malformed line {n} ({reason})")
            if warn is not None:
                warn(f"{path}: skipped its torn last line {n} (a run killed mid-write?)")
        return lines

    def recorded_info(self) -> dict | None:
        """RUN/config.json as written, or None where it is missing or unreadable: for readers that fall back
        (what a run being written has logged, the options a --resume reads); verify's check reports it."""
        try:
            info = json.loads(self.config.read_text())
        except (OSError, ValueError):  # UnicodeDecodeError is a ValueError
            return None
        return info if isinstance(info, dict) else None

    def progress(self) -> str:
        """``training run, step 120 of 500 in metrics.jsonl so far``: what a run being written has logged (its
        lines read leniently: a torn line is the writer's, not a fault)."""
        steps = [line["step"] for line in step_lines(self.metrics)[0]] if self.metrics.exists() else []
        total = (self.recorded_info() or {}).get("total_steps")
        if not steps:
            return "training run, no metrics line yet"
        return f"training run, step {max(steps)}" + (f" of {total}" if isinstance(total, int) else "") + \
            " in metrics.jsonl so far"

    # --- writing (train, under the lock) ----------------------------------------------------------
    def acquire_lock(self):
        """The run's lock (RUN/.laptnet/lock), acquired; ``.release()`` it when done."""
        from laptnet_cli.shards import OutputLock

        return OutputLock(self.path, self.LOCK).acquire()

    def prepare(self, restart: bool, step: int = 0, restore: dict | None = None) -> None:
        """Claim the folder (its kind marker), remove torn temporaries of a killed run, then either
        clear a run being replaced (``restart``) or cut a resumed one back to its checkpoint's
        ``step`` (``restore``: the checkpoint's own metrics line, put back when a kill lost it)."""
        from laptnet_cli.outputs import mark_folder
        from laptnet_cli.shards import remove_stale_temporaries

        mark_folder(self.path, RUN_KIND)
        remove_stale_temporaries(self.path, ".*.tmp-*", everything=True)  # torn writes of a killed run
        if restart:
            for path in (self.metrics, self.skipped, self.last, self.best):
                path.unlink(missing_ok=True)
            if self.tb.is_dir():
                import shutil

                shutil.rmtree(self.tb)
        else:
            _truncate_lines(self.metrics, step, restore)
            _truncate_lines(self.skipped, step)
        for kept, path in self.step_checkpoints():
            if restart or kept > step:  # of the run being replaced, or written after the resumed checkpoint
                path.unlink()

    def write_config(self, info: dict) -> None:
        _write_json(self.config, info)

    def write_distributed(self, info: dict) -> None:
        _write_json(self.distributed, info)

    def append_metrics(self, line: dict) -> None:
        _append_lines(self.metrics, [line])

    def append_skipped(self, lines: list) -> None:
        _append_lines(self.skipped, lines)

    def save_checkpoint(self, path: Path, payload: dict) -> None:
        """Write ``payload`` to ``path`` (:attr:`last`, :attr:`best`, a step checkpoint); a failed write says what the
        folder still holds."""
        from laptnet_cli.checkpoint import save_checkpoint

        save_checkpoint(path, payload, kept=self.kept_checkpoints)

    def kept_checkpoints(self) -> str:
        """What the folder still holds after a failed checkpoint write, read back from the files."""
        from laptnet_cli.checkpoint import load_checkpoint

        steps = {}
        for path in (self.last, self.best):
            try:
                steps[path.name] = int(load_checkpoint(path, check_weights=False)["step"])
            except (LaptnetError, TypeError, ValueError):
                steps[path.name] = None
        there = " and ".join(f"{name} of step {step}" for name, step in steps.items() if step is not None)
        if steps[self.LAST] is None:
            return (f"{self.path} holds {there or 'no checkpoint'}; free some space, then --resume starts again at "
                    "step 0")
        return (f"the checkpoints in {self.path} are intact ({there}); free some space, then --resume goes on from "
                f"step {steps[self.LAST]}")

    # --- checking (laptnet verify) ----------------------------------------------------------------
    def problems(self) -> list:
        """Every problem of the run folder, one line each naming its file (``laptnet verify RUN``)."""
        return self.report()[0]

    def report(self, check: Callable[[Path, dict], list] | None = None) -> tuple[list, str]:
        """``(problems, summary)``: config.json readable, metrics lines JSON with increasing steps,
        checkpoints that load and agree with config.json and with each other, metrics in step with
        last.pt, the run finished; ``summary`` the one line of what was checked. ``check(path, ckpt)``: more
        problems of each checkpoint that loads (verify's check of its train_config, which this basic module
        cannot make: it imports no command)."""
        problems = []
        info = self._config_info(problems)
        metrics = read_step_lines(self.metrics, problems) if self.metrics.exists() else []
        steps = [m["step"] for m in metrics]
        if steps != sorted(set(steps)):
            problems.append(f"{self.metrics}: steps are not increasing ({steps})")
        last, best = self._checkpoints(info, problems, check)
        kept = self._step_checkpoints(info, last, problems, check)
        total = info.get("total_steps") if info else None
        if last is not None:
            step = int(last["step"])
            if self.metrics.exists() and steps and steps[-1] != step:
                problems.append(f"{self.metrics}: ends at step {steps[-1]} but last.pt is at step {step} (killed "
                                "between the two? --resume puts them back in step)")
            elif not steps:
                problems.append(f"{self.metrics}: no line for last.pt's step {step}")
            if isinstance(total, int) and step < total:
                problems.append(f"{self.last}: at step {step} of {total}: the run is unfinished (--resume to go on)")
        skipped = read_step_lines(self.skipped, problems) if self.skipped.exists() else []
        summary = f"{self.path}: training run"
        if last is not None:
            summary += f" of {last.get('model')} at step {last['step']}" + (f" of {total}" if total else "")
            if best is not None:
                mean = (best.get("best") or {}).get("mean_iou")
                summary += f", best.pt at step {best['step']}" + (f" (mean IoU {mean:.4f})" if mean is not None else "")
        if kept:
            summary += f", {len(kept)} step checkpoint(s) (step-*.pt)"
        summary += f", {len(metrics)} metrics line(s)"
        if skipped:
            summary += f", {len(skipped)} skipped sample load(s) in skipped.jsonl"
        return problems, summary + "; checkpoints load and agree with config.json"

    def _config_info(self, problems: list) -> dict | None:
        if not self.config.exists():
            problems.append(f"{self.config}: missing; not a complete training run folder")
            return None
        try:
            info = json.loads(self.config.read_text())
            if not isinstance(info, dict) or not isinstance(info.get("config"), dict):
                raise ValueError("no 'config' object")
        except (ValueError, OSError) as exc:
            problems.append(f"{self.config}: malformed ({exc})")
            return None
        return info

    def _checkpoints(self, info: dict | None, problems: list, check=None) -> tuple:
        """``(last, best)`` checkpoint dicts (None where missing or unreadable), each checked
        against config.json and best.pt against last.pt."""
        ckpts = {}
        for path in (self.last, self.best):
            if not path.exists():
                problems.append(f"{path}: missing (no checkpoint written yet: the run stopped before its first)")
            else:
                ckpts[path] = load_or_note(path, problems, check)
        for path, ckpt in ckpts.items():
            if ckpt is not None and info is not None:
                problems += against_config(path, ckpt, info)
        last, best = ckpts.get(self.last), ckpts.get(self.best)
        if last is not None and best is not None:
            for key in ("classes", "grid", "preprocessing", "downsample", "model_config"):
                if last.get(key) != best.get(key):
                    problems.append(f"{self.best}: '{key}' differs from last.pt's ({best.get(key)} vs "
                                    f"{last.get(key)})")
            if int(best["step"]) > int(last["step"]):
                problems.append(f"{self.best}: at step {best['step']}, after last.pt's {last['step']}")
        return last, best

    def _step_checkpoints(self, info: dict | None, last: dict | None, problems: list, check=None) -> list:
        """The kept step checkpoints (--save-every): each loads, agrees with config.json, holds the
        step of its name, and is not after last.pt."""
        kept = []
        for step, path in self.step_checkpoints():
            ckpt = load_or_note(path, problems, check)
            if ckpt is None:
                continue
            kept.append(path)
            if info is not None:
                problems += against_config(path, ckpt, info)
            if int(ckpt["step"]) != step:
                problems.append(f"{path}: holds step {ckpt['step']}, not the step of its name")
            if last is not None and step > int(last["step"]):
                problems.append(f"{path}: at step {step}, after last.pt's {last['step']}")
        return kept


def checkpoint_run_input(checkpoint, option: str = "--checkpoint") -> tuple:
    """The folder of a checkpoint as an input of the write rule (spec §8): ``(name, folder, own_name)``
    when it is a training run folder (eval's report and CSV, viz's pictures may go inside it under a name
    outside its layout), ``(name, folder)`` otherwise (nothing may go inside it)."""
    from laptnet_cli.outputs import folder_kind

    folder = Path(checkpoint).expanduser().absolute().parent
    name = f"the run folder of {option}"
    return (name, folder, RunFolder.own_name) if folder_kind(folder) == RUN_KIND else (name, folder)


def load_or_note(path: Path, problems: list, check: Callable[[Path, dict], list] | None = None):
    """The checkpoint at ``path``, or None with the reason appended to ``problems``; ``check(path, ckpt)``'s
    problems of a checkpoint that loads are appended too."""
    from laptnet_cli.checkpoint import load_checkpoint

    try:
        ckpt = load_checkpoint(path)
    except LaptnetError as exc:
        problems.append(str(exc))
        return None
    if check is not None:
        problems += check(path, ckpt)
    return ckpt


def against_config(path: Path, ckpt: dict, info: dict) -> list:
    """A checkpoint against its run's config.json: classes, model and grid."""
    problems = []
    cfg, model_cfg = info.get("config") or {}, info.get("model_config") or {}
    if "classes" in cfg and list(ckpt["classes"]) != list(cfg["classes"]):
        problems.append(f"{path}: classes {ckpt['classes']} differ from config.json's {cfg['classes']}")
    if model_cfg and ckpt.get("model_config") != model_cfg:
        problems.append(f"{path}: model_config differs from config.json's")
    grid = ckpt.get("grid") or {}
    for key in ("xbound", "ybound", "zbound"):
        if key in model_cfg and [float(v) for v in grid.get(key, [])] != [float(v) for v in model_cfg[key]]:
            problems.append(f"{path}: grid {key} {grid.get(key)} differs from config.json's {model_cfg[key]}")
    return problems


#: The reason :func:`step_lines` gives for a line that is not JSON (one a kill cut off, if it is the last).
NOT_JSON = "not JSON"


def step_lines(path: Path) -> tuple[list, list]:
    """The one reader of a run's JSON-lines files (metrics.jsonl, skipped.jsonl): ``(lines, bad)``, the lines
    that are JSON objects with an integer ``step`` in file order, and ``(line number, reason, is the last
    line)`` of every other non-blank line (reason :data:`NOT_JSON` or ``no integer 'step'``). Each caller
    decides what a bad line means: a fault (verify), an error (viz), a line to drop (resume)."""
    texts = [(n, text) for n, text in enumerate(Path(path).read_text(errors="replace").splitlines(), start=1)
             if text.strip()]
    lines, bad = [], []
    for k, (n, text) in enumerate(texts):
        try:
            line = json.loads(text)
        except ValueError:
            bad.append((n, NOT_JSON, k == len(texts) - 1))
            continue
        if not isinstance(line, dict) or not isinstance(line.get("step"), int):
            bad.append((n, "no integer 'step'", k == len(texts) - 1))
            continue
        lines.append(line)
    return lines, bad


def read_step_lines(path: Path, problems: list) -> list:
    """:func:`step_lines`' lines; each bad line is a problem appended to ``problems`` (laptnet verify)."""
    lines, bad = step_lines(path)
    for n, reason, _ in bad:
        problems.append(f"{path}: line {n} is not JSON (cut off by a kill? --resume drops it)" if reason == NOT_JSON
                        else f"{path}: line {n} has no integer 'step'")
    return lines


def _truncate_lines(path: Path, step: int, restore: dict | None = None) -> None:
    """Drop lines written after the checkpoint being resumed (a run killed between the two) and a
    torn last line; ``restore``: the checkpoint's own line, put back when the kill came before it."""
    if not path.exists() and restore is None:
        return
    kept = [line for line in step_lines(path)[0] if line["step"] <= step] if path.exists() else []  # torn: dropped
    if restore is not None and not any(line["step"] == step for line in kept):
        kept.append(restore)
    from laptnet_cli.shards import atomic_write_bytes

    atomic_write_bytes(path, "".join(json.dumps(line) + "\n" for line in kept).encode())


def _append_lines(path: Path, lines: list) -> None:
    """Append JSON lines, flushed to disk (a torn last line of a killed run is dropped on resume)."""
    if not lines:
        return
    with open(path, "a") as f:
        f.write("".join(json.dumps(line) + "\n" for line in lines))
        f.flush()
        os.fsync(f.fileno())


def _write_json(path: Path, data: dict) -> None:
    from laptnet_cli.shards import atomic_write_bytes

    atomic_write_bytes(path, (json.dumps(data, indent=2) + "\n").encode())
