"""The built-in synthetic nuScenes world (``laptnet synth``).

No nuScenes data can be downloaded in every setting, so the project generates its own
nuScenes-format datasets: a procedural town per location (street grid, walkways, crossings, a
car park, buildings), an ego vehicle with the nuScenes sensor rig driving through it, vehicles,
pedestrians, cones and barriers, camera JPEGs and LiDAR sweeps ray-cast from the same 3-D world,
and the 13 tables, map expansion and splits that the official devkit reads. See
docs/synthetic-dataset.md.

Modules: ``layout`` (town and map expansion), ``actors`` (ego route, objects, tracks), ``rig``
(sensors), ``world`` (one scene), ``raycast`` (the shared ray caster), ``render`` (cameras),
``lidar`` (point clouds), ``writer`` (files and tables).
"""

from __future__ import annotations

from pathlib import Path

from laptnet_cli.errors import LaptnetError
from laptnet_cli.synth.layout import LOCATIONS
from laptnet_cli.synth.world import CONDITION_CYCLE

__all__ = ["generate_dataset", "make_config", "LOCATIONS", "CONDITION_CYCLE"]


def make_config(*, version: str = "v1.0-synth", seed: int = 0, scenes: int = 4, samples_per_scene: int = 8,
                image_size=(1600, 900), locations=None, conditions=None, render_scale: float | None = None):
    """Validate the options and return the :class:`SynthConfig` that determines the output.

    Tests use it to rebuild the world behind a written dataset (``world.SceneWorld(cfg, i)``).
    """
    from laptnet_cli.synth.world import SynthConfig, parse_condition

    if not isinstance(version, str) or not version or "/" in version or "\\" in version or version.startswith("."):
        raise LaptnetError(f"--version: '{version}' is not a usable folder name")
    if int(scenes) < 1:
        raise LaptnetError(f"--scenes: need at least 1 scene, got {scenes}")
    if int(samples_per_scene) < 1:
        raise LaptnetError(f"--samples-per-scene: need at least 1 sample, got {samples_per_scene}")
    try:
        width, height = (int(v) for v in image_size)
    except (TypeError, ValueError):
        raise LaptnetError(f"--image-size: expected WIDTH and HEIGHT, got {image_size!r}") from None
    if width < 32 or height < 32 or width > 8192 or height > 8192:
        raise LaptnetError(f"--image-size: {width}x{height} is outside 32..8192 pixels")
    locs = tuple(LOCATIONS) if not locations else tuple(locations)
    for loc in locs:
        if loc not in LOCATIONS:
            raise LaptnetError(f"--location: '{loc}' is not a nuScenes location (known: {', '.join(LOCATIONS)})")
    conds = CONDITION_CYCLE if not conditions else tuple(conditions)
    for c in conds:
        try:
            parse_condition(c)
        except ValueError:
            raise LaptnetError(f"--condition: '{c}' is not one of day, night, rain, night+rain") from None
    if render_scale is not None and not (0.1 <= float(render_scale) <= 1.0):
        raise LaptnetError(f"--render-scale: must lie in 0.1..1.0, got {render_scale}")
    return SynthConfig(version=version, seed=int(seed), scenes=int(scenes), samples_per_scene=int(samples_per_scene),
                       image_size=(width, height), locations=locs, conditions=conds,
                       render_scale=None if render_scale is None else float(render_scale))


def generate_dataset(
    out_dir,
    *,
    version: str = "v1.0-synth",
    seed: int = 0,
    scenes: int = 4,
    samples_per_scene: int = 8,
    image_size=(1600, 900),
    locations=None,
    progress: bool = True,
    conditions=None,
    workers: int | None = None,
    overwrite: bool = False,
    render_scale: float | None = None,
) -> dict:
    """Write a complete nuScenes-format dataset (DATAROOT = ``out_dir``) and return a summary.

    ``locations``: real location names cycled over the scenes (default: all four).
    ``conditions``: cycled over the scenes, each 'day', 'night', 'rain' or 'night+rain'
    (default: that cycle). ``workers``: processes (default: the cores this process may use, at most 8). The output is
    byte-identical for the same arguments (workers and progress aside). Raises LaptnetError for
    bad options or a non-empty ``out_dir`` without ``overwrite``.
    """
    from laptnet_cli.synth.writer import generate

    cfg = make_config(version=version, seed=seed, scenes=scenes, samples_per_scene=samples_per_scene,
                      image_size=image_size, locations=locations, conditions=conditions, render_scale=render_scale)
    return generate(cfg, Path(out_dir), progress=progress, workers=workers, overwrite=overwrite)
