"""RunFolder (the names of RUN/ and what verify checks of a run), one cell-centre formula, one zbound default."""

import shutil

import numpy as np
import pytest

from laptnet_cli.conventions import DEFAULT_ZBOUND, GridConfig
from laptnet_cli.errors import LaptnetError
from laptnet_cli.run_folder import RUN_KIND, RunFolder


def test_run_folder_names_the_files_of_a_run(tmp_path):
    run = RunFolder(tmp_path)
    names = {"config": "config.json", "metrics": "metrics.jsonl", "last": "last.pt", "best": "best.pt",
             "skipped": "skipped.jsonl", "metrics_png": "metrics.png", "distributed": "distributed.json"}
    for attribute, name in names.items():
        assert getattr(run, attribute) == tmp_path / name
    assert run.lock == tmp_path / ".laptnet" / "lock" and run.kind_file == tmp_path / ".laptnet" / "kind.json"
    assert RUN_KIND == "laptnet-run"
    assert not run.holds_run() and not run.looks_like_run()
    run.metrics.write_text('{"step": 1}\n')
    assert run.holds_run() and run.looks_like_run()


def test_a_trained_run_has_no_problems(trained_run):
    from laptnet_cli.outputs import folder_kind
    from laptnet_cli.verify import verify_output

    run = RunFolder(trained_run)
    assert run.holds_run() and folder_kind(trained_run) == RUN_KIND
    assert run.problems() == []
    problems, summary = run.report()
    assert problems == [] and summary.startswith(f"{trained_run}: training run of laptnet at step 20 of 20")
    assert verify_output(trained_run) == (problems, summary)
    assert [line["step"] for line in run.metrics_lines()] == [20]


def test_run_folder_problems_and_torn_metrics(trained_run, tmp_path):
    copy = RunFolder(shutil.copytree(trained_run, tmp_path / "run"))
    with open(copy.metrics, "a") as f:
        f.write('{"step": 2')  # a kill mid-write
    said = []
    assert [line["step"] for line in copy.metrics_lines(warn=said.append)] == [20]
    assert said == [f"{copy.metrics}: skipped its torn last line 2 (a run killed mid-write?)"]
    with pytest.raises(LaptnetError, match="malformed line 2"):
        copy.metrics_lines(tolerate_torn_last=False)
    assert copy.problems() == [f"{copy.metrics}: line 2 is not JSON (cut off by a kill? --resume drops it)"]
    copy.best.unlink()
    assert f"{copy.best}: missing (no checkpoint written yet: the run stopped before its first)" in copy.problems()
    copy.prepare(restart=False, step=20)  # what --resume does under the lock: the torn line goes
    assert copy.metrics.read_text().count("\n") == 1 and not copy.metrics.read_text().endswith('{"step": 2')
    assert copy.kind_file.is_file()


def test_kept_checkpoints_reads_the_files(trained_run, tmp_path):
    copy = RunFolder(shutil.copytree(trained_run, tmp_path / "run"))
    assert copy.kept_checkpoints() == (f"the checkpoints in {copy.path} are intact (last.pt of step 20 and best.pt "
                                       "of step 20); free some space, then --resume goes on from step 20")
    empty = RunFolder(tmp_path / "empty")
    assert empty.kept_checkpoints().endswith("holds no checkpoint; free some space, then --resume starts again at "
                                             "step 0")


def test_cell_centres_of_a_hand_worked_grid():
    grid = GridConfig((-2.0, 2.0, 1.0), (-1.0, 2.0, 0.5))  # H = 4, W = 6
    xs, ys = grid.cell_centres()
    assert xs.dtype == np.float64 and ys.dtype == np.float64
    assert xs.tolist() == [-1.5, -0.5, 0.5, 1.5]
    assert ys.tolist() == [-0.75, -0.25, 0.25, 0.75, 1.25, 1.75]
    from laptnet_cli.regions import band_masks

    near = band_masks(grid, [(0.0, 1.0)])[0]  # centres within 1 m of the ego: x +-0.5, y +-0.25 or +-0.75
    assert near.sum() == 8 and near[1:3, 0:4].all()


def test_one_zbound_default_and_train_help_from_train_config():
    import inspect

    from laptnet_cli import cli, model
    from laptnet_cli.coverage.stage import coverage
    from laptnet_cli.train.config import TrainConfig

    assert DEFAULT_ZBOUND == (-10.0, 10.0) and model.DEFAULT_ZBOUND is DEFAULT_ZBOUND
    assert TrainConfig().zbound == DEFAULT_ZBOUND
    assert inspect.signature(coverage).parameters["zbound"].default is DEFAULT_ZBOUND
    import typer

    # train --help states TrainConfig's defaults, appended in one way by cli.tidy_options (issue 31)
    helps = {p.name: p.help for p in typer.main.get_command(cli.app).commands["train"].params}
    ends = {name: helps[name].rsplit("Default: ", 1)[1] for name in ("batch_size", "zbound", "lr", "val_every",
                                                                     "model", "seed", "classes", "augment")}
    defaults = TrainConfig()
    assert ends == {"batch_size": "4.", "zbound": "-10 10.", "lr": "0.001.", "val_every": "500.",
                    "model": f"{defaults.model}.", "seed": f"{defaults.seed}.",
                    "classes": ",".join(defaults.classes) + ".", "augment": "on."}
