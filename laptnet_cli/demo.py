"""``laptnet demo``: the whole pipeline on the built-in synthetic world, each stage by its real code.

Output folder (fixed, documented in docs/demo.md)::

    DIR/data/            the synthetic nuScenes-format dataset (DATAROOT, version v1.0-synth)
    DIR/gt/              gen-gt output
    DIR/depth/           precompute-depth output
    DIR/runs/laptnet/       training run of LAPTNet   (config.json, metrics.jsonl, last.pt, best.pt, metrics.png)
    DIR/runs/lss/           training run of the LSS baseline (camera only), same budget
    DIR/runs/pointpillars/  training run of the LiDAR-only baseline, same budget
    DIR/runs/laptnet-pp/    with ``--models ...,laptnet-pp``: LAPTNet plus the pillar branch
    DIR/report.json         eval report (spec §7): a row per model and condition (all, night, rain)
    DIR/report.csv          the same as CSV
    DIR/viz/                a few sample pictures (cameras with depth, GT and every model's prediction)

A second run with the same DIR resumes: finished stages (a manifest, a run at its last step, a
report) are kept.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, replace
from pathlib import Path

from laptnet_cli.errors import LaptnetError
from laptnet_cli.outputs import DEMO_KIND  # the kind of the demo's folder (spec §8), re-exported

VERSION = "v1.0-synth"
#: Scene conditions in scene order; odd scenes are val, so both splits mix day, night and rain.
#: Any 4 or 8 first scenes give val scenes of night, rain (and day) and train scenes of all three.
CONDITIONS = ("day", "night", "night+rain", "rain", "rain", "day", "night", "night+rain")


@dataclass(frozen=True)
class DemoSize:
    """What decides the demo's cost (measured on 2 CPU cores, see docs/demo.md)."""

    scenes: int
    samples_per_scene: int
    image_size: tuple
    final_dim: tuple
    xbound: tuple
    steps: int
    batch_size: int
    encoder_width: int
    channels: int
    decoder_width: int


DEFAULT = DemoSize(
    scenes=8, samples_per_scene=10, image_size=(800, 450), final_dim=(128, 352), xbound=(-32.0, 32.0, 0.5),
    steps=800, batch_size=4, encoder_width=16, channels=32, decoder_width=16,
)
QUICK = DemoSize(
    scenes=8, samples_per_scene=6, image_size=(400, 225), final_dim=(64, 176), xbound=(-32.0, 32.0, 1.0),
    steps=500, batch_size=4, encoder_width=16, channels=32, decoder_width=16,
)
#: ``--size``: the quick size is the default (README's first command: minutes, not half an hour).
SIZES = {"quick": QUICK, "full": DEFAULT}
#: What a folder made before the sizes had these names recorded in demo.json.
OLD_SIZE_NAMES = {"default": "full"}
#: Training steps between checkpoints (each validates on the val scenes): a stopped demo loses at most these.
CHECKPOINT_EVERY = 50
#: The classes the demo trains: the two the paper's comparison is clearest on. Five small-class
#: heads in one tiny model on 2 CPU cores learnt vehicles far worse in the same budget (measured:
#: vehicle IoU 3-4 % after 300 quick steps with five classes, 10 % with these two).
CLASSES = ("vehicle", "drivable_area")
#: The models the demo trains by default: LAPTNet, the camera-only and the LiDAR-only baselines
#: (how much the LiDAR adds as depth, how much the cameras add over the LiDAR). ``--models`` picks others.
DEFAULT_MODELS = ("laptnet", "lss", "pointpillars")


#: The checkpoint of each run that the demo evaluates, one rule for every model: the last step (the same budget
#: each). best.pt is chosen on the val scenes that eval reports, which would flatter a model by its luckiest step.
EVALUATED = "last.pt"


def check_models(models) -> tuple:
    """The ``--models`` list: known names, each once, in the order given."""
    from laptnet_cli.model import MODEL_NAMES

    models = tuple(models)
    unknown = [m for m in models if m not in MODEL_NAMES]
    if not models or unknown:
        raise LaptnetError(f"--models: {', '.join(unknown) or 'none given'}: expected some of {', '.join(MODEL_NAMES)}")
    if len(set(models)) != len(models):
        raise LaptnetError(f"--models: {', '.join(models)} names a model twice")
    return models


def command_line(out, size: str = "quick", seed: int = 0, steps: int | None = None, models=DEFAULT_MODELS) -> str:
    """The ``laptnet demo ...`` command that makes (and, run again, resumes) this demo: what a stopped demo
    tells the user to rerun."""
    import shlex

    words = ["laptnet", "demo", "--out", shlex.quote(str(out))]
    words += ["--size", size] if size != "quick" else []
    words += ["--seed", str(seed)] if seed else []
    words += ["--steps", str(steps)] if steps is not None else []
    words += ["--models", ",".join(models)] if tuple(models) != DEFAULT_MODELS else []
    return " ".join(words)


def run_demo(out="demo", size: str = "quick", seed: int = 0, steps: int | None = None, console=None,
             models=DEFAULT_MODELS) -> dict:
    """Run (or resume) every stage; returns the eval report dict. ``models``: those trained and compared.
    Stopped anywhere (Ctrl-C, SIGTERM), the same command run again goes on: finished stages are kept and
    training resumes from its last checkpoint (every :data:`CHECKPOINT_EVERY` steps) exactly."""
    from rich.console import Console

    console = console or Console(stderr=True)
    if size not in SIZES:
        raise LaptnetError(f"--size: {size!r}: expected one of {', '.join(SIZES)}")
    rerun = command_line(out, size, seed, steps, models)
    try:
        return _run_demo(out, size, seed, steps, console, models, rerun)
    except KeyboardInterrupt:
        console.print(f"interrupted; rerun {rerun} to go on (finished stages and checkpoints are kept)",
                      markup=False, highlight=False, soft_wrap=True)
        raise SystemExit(130) from None


def _run_demo(out, size_name: str, seed: int, steps, console, models, rerun: str) -> dict:
    """Every stage in order, each by its real code: the data (:func:`_make_data`), one training run per model
    (:func:`_train_models`), eval (:func:`_evaluate`), the pictures and the table (:func:`_show`)."""
    import torch

    from laptnet_cli.runtime import default_workers

    models = check_models(models)
    size = SIZES[size_name]
    if steps is not None:
        if steps < 1:
            raise LaptnetError(f"--steps: must be >= 1, got {steps}")
        size = replace(size, steps=steps)
    layout = _claim_folder(out, {"seed": int(seed), "size": size_name})
    gpu, quick = torch.cuda.is_available(), size_name == "quick"
    console.print(
        f"[bold]laptnet demo[/] in {layout.path} ({size_name} size, seed {seed}); "
        f"{'training on the GPU' if gpu else 'training on the CPU (no GPU found), ' + _cpu_precision_note(quick)}"
    )
    stages, workers = _Stages(console), default_workers()
    _make_data(stages, layout, size, seed, workers, console)
    checkpoints = _train_models(stages, layout, size, seed, models, console, rerun)
    _evaluate(stages, layout, checkpoints, console)
    return _show(stages, layout, models, checkpoints, console)


class _Stages:
    """Runs the demo's stages in order: one finished earlier is kept (said in a dim line), the others run;
    the time of each is kept for the closing line."""

    def __init__(self, console):
        self.console, self.timings, self.ran = console, {}, set()

    def __call__(self, name: str, done, fn) -> None:
        t0 = time.perf_counter()
        if done():
            self.console.print(f"[dim]{name}: finished earlier, kept[/]")
        else:
            self.console.rule(name)
            fn()
            self.ran.add(name)
        self.timings[name] = time.perf_counter() - t0

    def summary(self) -> str:
        return "stage times: " + ", ".join(f"{k} {f'{v:.0f} s' if k in self.ran else 'kept'}"
                                          for k, v in self.timings.items())


def _claim_folder(out, settings: dict) -> DemoFolder:
    """The write rule for ``--out`` (a new or empty folder, or an earlier demo's), marked as the demo's, and its
    settings (seed, size) recorded, or checked against an earlier run's."""
    from laptnet_cli.outputs import check_output_folder, mark_folder

    layout = DemoFolder(out)  # the folder's parts, named once
    check_output_folder(layout.path, DEMO_KIND, "--out", command="demo")
    layout.path.mkdir(parents=True, exist_ok=True)
    mark_folder(layout.path, DEMO_KIND)
    recorded = layout.settings
    if recorded.exists():
        before = json.loads(recorded.read_text())
        if isinstance(before, dict) and before.get("size") in OLD_SIZE_NAMES:
            before = {**before, "size": OLD_SIZE_NAMES[before["size"]]}
        if before != settings:
            raise LaptnetError(
                f"{recorded}: this folder holds a demo made with {before}, not {settings}; "
                "choose another --out or delete this one"
            )
    else:
        recorded.write_text(json.dumps(settings) + "\n")
    return layout


def _make_data(stages: _Stages, layout: DemoFolder, size: DemoSize, seed: int, workers: int, console) -> None:
    """synth (the world; a stamp when whole), gen-gt and precompute-depth."""
    from laptnet_cli.conventions import GridConfig
    from laptnet_cli.depth.stage import precompute_depth
    from laptnet_cli.gt.stage import generate_gt
    from laptnet_cli.synth import generate_dataset

    data, gt_dir, depth_dir = layout.data, layout.gt, layout.depth
    stamp = layout.data / DemoFolder.COMPLETE
    stages(
        "synth",
        stamp.exists,
        lambda: (
            generate_dataset(
                data,
                version=VERSION,
                seed=seed,
                scenes=size.scenes,
                samples_per_scene=size.samples_per_scene,
                image_size=size.image_size,
                conditions=CONDITIONS,
                workers=workers,
                overwrite=True,
                progress=True,
            ),
            stamp.write_text("done\n"),
        ),
    )
    grid = GridConfig(size.xbound, size.xbound)
    stages(
        "gen-gt",
        lambda: (gt_dir / "manifest.json").exists(),
        lambda: generate_gt(data, VERSION, gt_dir, grid=grid, workers=workers, console=console),
    )
    stages(
        "precompute-depth",
        lambda: (depth_dir / "manifest.json").exists(),
        lambda: precompute_depth(
            data, VERSION, depth_dir, factors=(16,), final_dim=size.final_dim, workers=workers, console=console
        ),
    )


def _train_models(stages: _Stages, layout: DemoFolder, size: DemoSize, seed: int, models, console,
                  rerun: str) -> dict:
    """One training run per model, the same budget each, resumed from its last checkpoint when stopped;
    ``{model: the checkpoint eval reads}``."""
    from laptnet_cli.run_folder import RunFolder
    from laptnet_cli.train.stage import train

    common = dict(
        classes=CLASSES,
        encoder="resnet18",
        encoder_width=size.encoder_width,
        channels=size.channels,
        decoder_width=size.decoder_width,
        steps=size.steps,
        batch_size=size.batch_size,
        val_every=max(1, min(CHECKPOINT_EVERY, size.steps)),  # a checkpoint at each: a rerun goes on from it
        seed=seed,
        lr=2e-3,
    )
    checkpoints = {}
    for model in models:
        run = RunFolder(layout.run(model))
        checkpoints[model] = run.path / EVALUATED  # one rule for every model (EVALUATED)

        def finished(run=run):
            return _run_step(run.last) >= size.steps

        def fit(run=run, model=model):
            resume = run.last.exists()
            train(
                layout.data,
                VERSION,
                layout.gt,
                layout.depth,
                run.path,
                dict(common, model=model),
                resume=resume,
                overwrite=not resume,
                console=console,
                resume_with=f"rerun {rerun}",
            )

        stages(f"train {model}", finished, fit)
    return checkpoints


def _evaluate(stages: _Stages, layout: DemoFolder, checkpoints: dict, console) -> None:
    """eval of every model's checkpoint on the val scenes (all, night, rain; range bands), unless the report
    there was made from the current checkpoints."""
    from laptnet_cli.eval.format import read_report
    from laptnet_cli.eval.inputs import EvalOptions
    from laptnet_cli.eval.stage import evaluate

    def run_eval():
        evaluate(
            EvalOptions(
                list(checkpoints.values()),
                layout.data,
                VERSION,
                layout.gt,
                layout.depth,
                split="val",
                conditions=("all", "night", "rain"),
                report=layout.report,
                csv_path=layout.csv,
                distance_bands="0,10,20,32",
            ),
            console=console,
            summary=False,  # the table is printed once, by _show, whether eval ran now or earlier
        )

    def evaluated() -> bool:  # the report exists and was made from the current checkpoints
        if not layout.report.exists():
            return False
        rows = [r for r in read_report(layout.report)["rows"] if r.get("checkpoint")]
        steps = {r["model"]: r["step"] for r in rows}
        return set(steps) == set(checkpoints) and all(steps[m] == _run_step(p) for m, p in checkpoints.items())

    stages("eval", evaluated, run_eval)


def _show(stages: _Stages, layout: DemoFolder, models, checkpoints: dict, console) -> dict:
    """The training curves, the example pictures, the report's table and where everything is; the report."""
    from laptnet_cli import viz
    from laptnet_cli.eval.format import read_report
    from laptnet_cli.eval.table import print_table
    from laptnet_cli.run_folder import RunFolder

    for model in models:
        viz.draw_metrics(layout.run(model))
    result = read_report(layout.report)
    _draw_examples(layout.path, layout.data, layout.gt, layout.depth, checkpoints, fresh="eval" in stages.ran)
    print_table(result, console)
    plots = [str(RunFolder(layout.run(model)).metrics_png) for model in models]
    console.print(f"report: {layout.report}\ncsv: {layout.csv}\nmetrics plots: {', '.join(plots)}\n"
                  f"pictures: {layout.viz}")
    console.print(stages.summary())
    return result


#: Wall times of the whole demo measured per CPU class (docs/demo.md#measured): (quick, default).
#: bf16: estimated from the two-model runs of 2026-12-15 (the third, LiDAR-only model trains fastest);
#: fp32: both measured from a fresh clone with the default three models (2026-12-22, 2-core AVX2 AMD EPYC:
#: 4 min 43 s and 22 min 11 s).
MEASURED_MINUTES = {"bf16": ("about 3 minutes", "about 9 minutes"),
                    "fp32": ("about 4 minutes", "about 22 minutes")}


def _cpu_precision_note(quick: bool) -> str:
    """What the demo trains in on this CPU and why, with the time measured on such a CPU."""
    from laptnet_cli.device import cpu_has_fast_bf16

    if cpu_has_fast_bf16():
        precision, why = "bf16", "this CPU computes bf16 natively (AMX / AVX512-BF16)"
    else:
        precision, why = "fp32", "no native bf16 on this CPU (no AMX / AVX512-BF16)"
    minutes = MEASURED_MINUTES[precision][0 if quick else 1]
    return f"{precision}: {why}; {minutes} on 2 such cores"


def _run_step(path: Path) -> int:
    if not path.exists():
        return 0
    from laptnet_cli.checkpoint import load_checkpoint

    return int(load_checkpoint(path)["step"])


def _draw_examples(out: Path, data, gt_dir, depth_dir, checkpoints, fresh: bool, count: int = 2) -> None:
    """The first samples of the first val scenes, one picture each with every model's prediction
    (redrawn when the evaluation ran again)."""
    from laptnet_cli.nuscenes import NuScenesDataset
    from laptnet_cli.viz import draw_samples

    target = DemoFolder(out).viz
    if target.exists() and any(target.glob("*.png")) and not fresh:
        return
    dataset = NuScenesDataset(data, VERSION)
    val = [s for s in dataset.samples(["val"])]
    picks, seen = [], set()
    for s in val:
        if s.scene_name not in seen:
            seen.add(s.scene_name)
            picks.append(s.token)
        if len(picks) == count:
            break
    # one picture per sample with both models' rows (the cameras and GT drawn once)
    draw_samples(data, VERSION, gt_dir, target, depth_dir, list(checkpoints.values()), picks)


# --- the demo folder: its layout and its check (laptnet verify DIR) --------------------------------------
class DemoFolder:
    """The one place that names the parts of a ``laptnet demo --out DIR`` folder (the module docstring,
    docs/demo.md), in stage order, and checks them: :meth:`parts` is what ``laptnet verify DIR`` prints."""

    DATA, GT, DEPTH, RUNS = "data", "gt", "depth", "runs"
    REPORT, CSV, VIZ = "report.json", "report.csv", "viz"
    SETTINGS = "demo.json"
    COMPLETE = ".laptnet-demo-complete"  # in DATA: the synthetic dataset was written whole
    PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"

    def __init__(self, path):
        self.path = Path(path)
        self.data, self.gt, self.depth, self.runs = (self.path / n for n in (self.DATA, self.GT, self.DEPTH, self.RUNS))
        self.report, self.csv, self.viz = (self.path / n for n in (self.REPORT, self.CSV, self.VIZ))
        self.settings = self.path / self.SETTINGS

    def run(self, model: str) -> Path:
        """The training run folder of ``model``."""
        return self.runs / model

    def parts(self, check) -> list:
        """``[(problems, summary)]``: each part the folder holds, checked by ``check(path)`` (verify's check of
        that output: a folder or a report), then the folder's own closing entry. A part not there is one
        problem (the demo stopped before that stage: run it again to finish), unless an earlier part is being
        written now (the demo is running: later parts come after it)."""
        from laptnet_cli.eval.format import csv_against_report
        from laptnet_cli.shards import is_live

        again = f"run laptnet demo --out {self.path} again to finish it"
        parts, live = [], False

        def add(part):
            nonlocal live
            parts.append(part)
            live = live or any(is_live(line) for line in part[0])
            return part

        def missing(path: Path, stage: str):
            if not live:
                add(([f"{path}: missing (the demo stopped before {stage}; {again})"], ""))

        settings = _read_json(self.settings)
        if not isinstance(settings, dict):
            add(([f"{self.settings}: missing or not JSON (the demo's seed and size)"], ""))
        if self.data.is_dir():
            add(self._data_problems(again))
        else:
            missing(self.data, "synth")
        for folder, stage in ((self.gt, "gen-gt"), (self.depth, "precompute-depth")):
            if folder.is_dir():
                add(check(folder))
            else:
                missing(folder, stage)
        runs = sorted(p for p in self.runs.iterdir() if p.is_dir()) if self.runs.is_dir() else []
        for run in runs:
            add(check(run))
        if not runs:
            missing(self.runs, "training")
        report_part = add(check(self.report)) if self.report.is_file() else missing(self.report, "eval")
        table_part = add(check(self.csv)) if self.csv.is_file() else missing(self.csv, "eval")  # None: missing
        if report_part and table_part and not report_part[0] and not table_part[0]:
            add((csv_against_report(self.csv, self.report), f"{self.csv}: the same counts as {self.REPORT}"))
        if report_part and not report_part[0] and not live:
            add(self._report_against_runs(runs))
        if self.viz.is_dir():
            add(self._picture_problems(again))
        else:
            missing(self.viz, "its pictures")
        checked = sum(1 for _, summary in parts if summary)
        size = f" ({settings.get('size')} size, seed {settings.get('seed')})" if isinstance(settings, dict) else ""
        parts.append(([], f"{self.path}: laptnet demo folder{size}, {checked} check(s) of its parts, all whole"))
        return parts

    def _data_problems(self, again: str) -> tuple[list, str]:
        """The synthetic dataset: finished (its stamp) and its tables there; files are not re-read one by one."""
        data = self.data
        if not (data / self.COMPLETE).is_file():
            return [f"{data}: the synthetic dataset is unfinished (no {self.COMPLETE} stamp; {again})"], ""
        versions = [p for p in sorted(data.iterdir()) if p.is_dir() and (p / "scene.json").is_file()]
        if not versions:
            return [f"{data}: no table folder (a folder with scene.json) in the synthetic dataset"], ""
        problems, counts = [], {}
        for table in ("scene", "sample", "sample_data"):
            where = versions[0] / f"{table}.json"
            rows = _read_json(where)
            if not isinstance(rows, list):
                problems.append(f"{where}: missing or not a JSON list")
            else:
                counts[table] = len(rows)
        summary = (f"{data}: synthetic dataset {versions[0].name}, {counts.get('scene')} scenes, "
                   f"{counts.get('sample')} samples (tables read; images and LiDAR files not re-read)")
        return problems, summary

    def _report_against_runs(self, runs: list) -> tuple[list, str]:
        """Each row's checkpoint is the file of a run there that the demo evaluates (:data:`EVALUATED`, last.pt), of
        the step the row says (a report made from the current checkpoints, as the demo keeps it)."""
        from laptnet_cli.checkpoint import load_checkpoint
        from laptnet_cli.eval.format import read_report
        from laptnet_cli.run_folder import RunFolder

        report = self.report
        data = read_report(report)  # checked whole by the caller
        steps = {}
        for run in runs:
            evaluated = RunFolder(run).path / EVALUATED
            try:
                steps[evaluated] = int(load_checkpoint(evaluated, check_weights=False)["step"])
            except (LaptnetError, TypeError, ValueError, KeyError):
                continue
        problems = []
        for k, row in enumerate(data["rows"]):
            path = Path(row["checkpoint"])
            # by path, else by runs/<model>/last.pt: a demo folder copied elsewhere keeps its reports
            match = next((p for p in steps if p.resolve() == path.resolve()), None) or next(
                (p for p in steps if p.parts[-3:] == path.parts[-3:]), None)
            if match is None:
                where = self.runs if runs else self.RUNS
                problems.append(f"{report}: rows[{k}] is of {path}, not a {EVALUATED} of {where}")
            elif isinstance(row.get("step"), int) and row["step"] != steps[match]:
                problems.append(f"{report}: rows[{k}] is of step {row['step']} of {match}, which is now at step "
                                f"{steps[match]} (stale: run laptnet demo again to re-evaluate)")
        return problems, f"{report}: its rows are of the runs' current {EVALUATED}"

    def _picture_problems(self, again: str) -> tuple[list, str]:
        viz = self.viz
        pictures = sorted(viz.glob("*.png"))
        if not pictures:
            return [f"{viz}: no picture (*.png) ({again})"], ""
        problems = []
        for path in pictures:
            try:
                with open(path, "rb") as f:
                    head = f.read(len(self.PNG_SIGNATURE))
            except OSError as exc:
                problems.append(f"{path}: cannot read ({exc.strerror or exc})")
                continue
            if head != self.PNG_SIGNATURE or path.stat().st_size < 64:
                problems.append(f"{path}: not a whole PNG file")
        return problems, f"{viz}: {len(pictures)} PNG picture(s)"


def _read_json(path: Path):
    """A JSON file's value, or None when it cannot be read or parsed (the check says what is missing)."""
    try:
        return json.loads(Path(path).read_text())
    except (OSError, ValueError, UnicodeDecodeError):
        return None
