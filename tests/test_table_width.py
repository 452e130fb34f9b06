"""Tables a person reads are whole when the output is not a terminal (a scheduler's log, ``| tee``, CI):
rich cuts a table to 80 columns there (``pointp…``, ``drivab…``, ``nig…``); laptnet prints it at its own
width. The console here is rich's own, writing to a StringIO (not a terminal), as under ``> log``."""

from __future__ import annotations

import io

from rich.console import Console


def _result(classes=("vehicle", "human", "movable_object", "drivable_area", "walkway", "ped_crossing")):
    rows = []
    for model in ("laptnet", "lss", "pointpillars", "laptnet-pp"):
        for condition in ("all", "night", "rain"):
            values = {c: {"intersection": 1, "union": 3, "iou": 1 / 3} for c in classes}
            rows.append({"checkpoint": f"/runs/{model}/last.pt", "model": model, "condition": condition,
                         "scenes": 2, "samples": 20, "classes": values,
                         "bands": {"0-10 m": values, "10-20 m": values}})
    return {"split": "val", "raster_rule": "exact", "rows": rows,
            "all_positive_iou": {"all": {c: 0.02 for c in classes}}}


def _log_console(width=None):
    buffer = io.StringIO()
    console = Console(file=buffer, width=width, color_system=None)
    assert not console.is_terminal
    return console, buffer


def test_eval_table_is_whole_in_a_log():
    from laptnet_cli.eval.table import print_table

    console, buffer = _log_console()
    assert console.width == 80 or console.width > 0  # rich's guess: what it would cut the table to
    print_table(_result(), console)
    text = buffer.getvalue()
    assert "…" not in text
    for word in ("pointpillars", "laptnet-pp", "drivable_area", "movable_object", "ped_crossing", "night",
                 "pointpillars/last.pt", "10-20 m", "all-positive", "mean IoU"):
        assert word in text, word
    widest = max(len(line) for line in text.splitlines())
    assert widest > 80  # it did not fit 80 columns, and is whole
    assert console.width == Console(file=io.StringIO(), color_system=None).width  # the console is as it was


def test_a_terminal_keeps_its_width():
    from laptnet_cli.eval.table import print_table

    buffer = io.StringIO()
    console = Console(file=buffer, width=70, force_terminal=True, color_system=None)
    print_table(_result(), console)
    assert max(len(line) for line in buffer.getvalue().splitlines()) <= 70


def test_a_narrow_table_is_not_widened():
    from rich.table import Table

    from laptnet_cli.runtime import print_whole

    console, buffer = _log_console(width=80)
    table = Table(title="t")
    table.add_column("a")
    table.add_row("x")
    print_whole(console, table)
    assert max(len(line) for line in buffer.getvalue().splitlines()) < 20


def test_info_scene_table_is_whole_in_a_log(synth_root):
    from laptnet_cli.info import print_dataset_info

    console, buffer = _log_console()
    summary = print_dataset_info(synth_root, "v1.0-synth", check_files=False, console=console)
    text = buffer.getvalue()
    assert "…" not in text
    for scene in summary["scene_list"]:
        line = next(x for x in text.splitlines() if scene["name"] in x)
        assert scene["description"] in line, (scene["description"], line)
