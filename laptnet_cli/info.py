"""``laptnet info``: the summary a new user runs first on a dataset."""

from __future__ import annotations

from collections import Counter

from rich.console import Console
from rich.table import Table

from laptnet_cli.conditions import matches_condition
from laptnet_cli.conventions import BOX_CLASSES, MAP_LINE_LAYERS
from laptnet_cli.errors import LaptnetError
from laptnet_cli.nuscenes import NuScenesDataset
from laptnet_cli.runtime import describe_load, load_dataset, print_whole

SUMMARY_CONDITIONS = ("night", "rain", "day", "dry")


def dataset_summary(ds: NuScenesDataset, check_files: bool = True) -> dict:
    """Counts of scenes, samples, splits, conditions, boxes, map layers and missing key-frame files."""
    samples = ds.samples()
    per_scene = Counter(s.scene_token for s in samples)
    scenes = ds.scenes
    splits = {}
    for scene in scenes:
        entry = splits.setdefault(scene.split or "(none)", {"scenes": 0, "samples": 0})
        entry["scenes"] += 1
        entry["samples"] += per_scene[scene.token]
    conditions = {}
    for cond in SUMMARY_CONDITIONS:
        hit = [s for s in scenes if matches_condition(s.description, cond)]
        by_split = Counter()
        for s in hit:
            by_split[s.split or "(none)"] += per_scene[s.token]
        conditions[cond] = {"scenes": len(hit), "samples": sum(per_scene[s.token] for s in hit),
                            "samples_by_split": {name: by_split[name] for name in splits}}
    scene_rows = [{"name": s.name, "split": s.split or "(none)", "description": s.description,
                   "samples": per_scene[s.token]} for s in sorted(scenes, key=lambda s: s.name)]
    boxes = Counter()
    for s in samples:
        for name in ds.annotations(s.token).category:
            cls = next((c for c, prefix in BOX_CLASSES.items() if name.startswith(prefix)), "other")
            boxes[cls] += 1
    maps = {}
    for location in ds.locations:
        try:
            m = ds.map(location)
            maps[location] = {layer: len(m.lines(layer)[0]) if layer in MAP_LINE_LAYERS else len(m.polygons(layer))
                              for layer in m.layer_names}
        except LaptnetError as exc:
            maps[location] = {"error": str(exc)}
    missing, checked = [], 0
    if check_files:
        for s in samples:
            for token in s.data.values():
                sd = ds.sample_data(token)
                checked += 1
                if not (ds.dataroot / sd.filename).exists():
                    missing.append(sd.filename)
    return {
        "dataroot": str(ds.dataroot),
        "version": ds.version,
        "load_seconds": ds.load_seconds,
        "scenes": len(scenes),
        "samples": len(samples),
        "locations": dict(Counter(s.location for s in scenes)),
        "splits": splits,
        "conditions": conditions,
        "scene_list": scene_rows,
        "boxes": dict(boxes),
        "maps": maps,
        "files_checked": checked,
        "missing_files": missing,
    }


#: ``info`` lists the scenes of a dataset of at most this many without being asked (v1.0-mini: 10).
LIST_SCENES_UP_TO = 40


def print_dataset_info(dataroot, version: str, check_files: bool = True, console: Console | None = None,
                       list_scenes: bool | None = None) -> dict:
    """Print the summary; ``list_scenes`` None: the scene table only for a small dataset."""
    console = console or Console()
    ds = load_dataset(dataroot, version, console)
    summary = dataset_summary(ds, check_files=check_files)
    console.print(f"[bold]{summary['dataroot']}[/bold]  version [bold]{version}[/bold]  ({describe_load(ds)})")
    console.print(f"scenes {summary['scenes']}   samples {summary['samples']}")
    console.print("locations: " + ", ".join(f"{loc} ({n} scenes)" for loc, n in sorted(summary["locations"].items())))

    split_names = list(summary["splits"])
    table = Table(title="splits and conditions (samples per split)")
    table.add_column("group")
    table.add_column("scenes", justify="right")
    table.add_column("samples", justify="right")
    for name in split_names:
        table.add_column(name, justify="right")
    for name, entry in summary["splits"].items():
        table.add_row(f"split {name}", str(entry["scenes"]), str(entry["samples"]),
                      *(str(entry["samples"]) if other == name else "" for other in split_names))
    for name, entry in summary["conditions"].items():
        table.add_row(f"condition {name}", str(entry["scenes"]), str(entry["samples"]),
                      *(str(entry["samples_by_split"][other]) for other in split_names))
    print_whole(console, table)
    rows = summary["scene_list"]
    if list_scenes or (list_scenes is None and len(rows) <= LIST_SCENES_UP_TO):
        scenes = Table(title="scenes")
        for column in ("scene", "split", "samples", "description"):
            scenes.add_column(column, justify="right" if column == "samples" else "left")
        for row in rows:
            scenes.add_row(row["name"], row["split"], str(row["samples"]), row["description"])
        print_whole(console, scenes)
    elif list_scenes is None:
        console.print(f"{len(rows)} scenes (--scenes lists them: name, split, samples, description)")

    console.print("boxes: " + (", ".join(f"{k} {v}" for k, v in sorted(summary["boxes"].items())) or "none"))
    layers = Table(title="map layers (polygons; lines for road_divider, lane_divider)")
    layers.add_column("location")
    layers.add_column("layers")
    for loc, entry in summary["maps"].items():
        text = entry["error"] if "error" in entry else ", ".join(f"{k} {v}" for k, v in entry.items())
        layers.add_row(loc, text)
    print_whole(console, layers)
    if check_files:
        missing = summary["missing_files"]
        console.print(f"key-frame files: {summary['files_checked']} checked, {len(missing)} missing")
        for name in missing[:10]:
            console.print(f"  missing: {name}")
        if len(missing) > 10:
            console.print(f"  ... and {len(missing) - 10} more")
    return summary
