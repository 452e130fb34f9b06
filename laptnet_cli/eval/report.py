"""The eval report (spec §7): rows of intersections and unions, as JSON, CSV and a table."""

from __future__ import annotations

import csv
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from laptnet_cli.eval.regions import band_name

FORMAT = "laptnet-eval"


@dataclass
class Row:
    """The counts of one (checkpoint, condition) row: (n_classes,) and per band (n_bands, n_classes)."""

    checkpoint: str
    model: str
    condition: str
    classes: tuple
    intersection: np.ndarray
    union: np.ndarray
    band_intersection: np.ndarray
    band_union: np.ndarray
    samples: int = 0
    scenes: frozenset = frozenset()

    def classes_dict(self, inter=None, union=None) -> dict:
        inter = self.intersection if inter is None else inter
        union = self.union if union is None else union
        return {
            name: {"intersection": int(i), "union": int(u), "iou": (int(i) / int(u) if u else None)}
            for name, i, u in zip(self.classes, inter.tolist(), union.tolist(), strict=True)
        }


def repeat_per_condition(ckpts, times):
    for _, ckpt in ckpts:
        for _ in range(times):
            yield ckpt


def row_json(row: Row, bands, ckpt) -> dict:
    out = {
        "checkpoint": row.checkpoint,
        "model": row.model,
        "condition": row.condition,
        "scenes": len(row.scenes),
        "samples": row.samples,
        "step": int(ckpt["step"]),
        "encoder": ckpt["model_config"].get("encoder"),
        "downsample": list(ckpt["downsample"]),
        "classes": row.classes_dict(),
    }
    if bands:
        out["bands"] = {
            band_name(b): row.classes_dict(row.band_intersection[k], row.band_union[k]) for k, b in enumerate(bands)
        }
    return out



def write_csv(path, result: dict) -> None:
    """One line per (row, band, class): checkpoint, model, condition, band, scenes, samples, class, I, U, IoU."""
    import io

    from laptnet_cli.shards import atomic_write_bytes

    buffer = io.StringIO()
    writer = csv.writer(buffer)
    writer.writerow(
        ["checkpoint", "model", "condition", "band", "scenes", "samples", "class", "intersection", "union", "iou"]
    )
    for row in result["rows"]:
        groups = [("all", row["classes"])] + list(row.get("bands", {}).items())
        for band, classes in groups:
            for name, v in classes.items():
                iou = "" if v["iou"] is None else f"{v['iou']:.6f}"
                writer.writerow(
                    [
                        row["checkpoint"],
                        row["model"],
                        row["condition"],
                        band,
                        row["scenes"],
                        row["samples"],
                        name,
                        v["intersection"],
                        v["union"],
                        iou,
                    ]
                )
    atomic_write_bytes(Path(path), buffer.getvalue().encode())


def print_table(result: dict, console) -> None:
    """A row per (checkpoint, condition), a column per class (IoU %), with the all-positive reference."""
    from rich.table import Table

    classes = []
    for row in result["rows"]:
        classes += [c for c in row["classes"] if c not in classes]
    table = Table(title=f"IoU % on split '{result['split']}' ({result['raster_rule']} labels)")
    for name in ("model", "checkpoint", "condition", "scenes", "samples"):
        table.add_column(name, justify="right" if name in ("scenes", "samples") else "left")
    for name in classes:
        table.add_column(name, justify="right")

    def pct(v):
        return "-" if v is None else f"{100 * v:.1f}"

    for row in result["rows"]:
        table.add_row(
            row["model"],
            Path(row["checkpoint"]).name,
            row["condition"],
            str(row["scenes"]),
            str(row["samples"]),
            *[pct(row["classes"][c]["iou"]) if c in row["classes"] else "" for c in classes],
        )
    for condition, ious in (result.get("all_positive_iou") or {}).items():
        table.add_row("[dim]all-positive[/]", "", condition, "", "", *[pct(ious.get(c)) for c in classes])
    console.print(table)
    for row in result["rows"]:
        for band, values in row.get("bands", {}).items():
            console.print(
                f"  {row['model']} {row['condition']} {band}: "
                + "  ".join(f"{c} {pct(v['iou'])}" for c, v in values.items())
            )
