"""Scene splits (spec §1): the official nuScenes lists built in, ``splits.json`` for other datasets."""

from __future__ import annotations

import json
from functools import lru_cache
from importlib import resources
from pathlib import Path

from laptnet_cli.errors import LaptnetError
from laptnet_cli.nuscenes.jsonfile import read_json


@lru_cache(maxsize=1)
def official_splits() -> dict[str, tuple[str, ...]]:
    """The official nuScenes scene lists: train, val, test, mini_train, mini_val (scene names)."""
    text = resources.files("laptnet_cli.nuscenes").joinpath("official_splits.json").read_text()
    return {name: tuple(scenes) for name, scenes in json.loads(text).items()}


def load_splits_file(path: Path) -> dict[str, list[str]]:
    """Read ``splits.json``: an object mapping split names to lists of scene names."""
    data = read_json(path, dict)
    if not all(
        isinstance(k, str) and isinstance(v, list) and all(isinstance(s, str) for s in v) for k, v in data.items()
    ):
        raise LaptnetError(f"{path}: expected an object mapping split names to lists of scene names")
    return data


def split_lists(version_dir: Path, version: str, scene_names=None) -> dict[str, tuple[str, ...]]:
    """The split lists that apply to a version folder, in the order that decides ties.

    ``splits.json`` when the folder has one; otherwise mini_train/mini_val for a version whose name
    ends in ``mini``, and train/val/test for any other version. With ``scene_names`` (the scene
    table's), a ``splits.json`` naming a scene the table does not hold is refused (its samples would
    silently vanish from that split); the official lists (of the full dataset) are not checked.
    """
    custom = Path(version_dir) / "splits.json"
    if custom.exists():
        lists = {name: tuple(scenes) for name, scenes in load_splits_file(custom).items()}
        if scene_names is not None:
            known = set(scene_names)
            for name, scenes in lists.items():
                unknown = [s for s in scenes if s not in known]
                if unknown:
                    more = f" (and {len(unknown) - 1} more)" if len(unknown) > 1 else ""
                    raise LaptnetError(f"{custom}: split '{name}' names scene '{unknown[0]}'{more}, which "
                                       f"{Path(version_dir) / 'scene.json'} does not hold")
        return lists
    official = official_splits()
    names = ("mini_train", "mini_val") if version.endswith("mini") else ("train", "val", "test")
    return {name: official[name] for name in names}


def assign_splits(scene_names, lists: dict[str, tuple[str, ...]]) -> dict[str, str]:
    """Split of each scene: the first list that names it, ``""`` when none does."""
    first: dict[str, str] = {}
    for split, scenes in lists.items():
        for scene in scenes:
            first.setdefault(scene, split)
    return {name: first.get(name, "") for name in scene_names}
