"""One TOML file per experiment, for every command: ``laptnet --config exp.toml COMMAND ...``.

Top-level keys apply to every command that has an option of that name (``dataroot``, ``version``,
``gt``, ``depth``, ...); a ``[command]`` table (``[train]``, ``[eval]``, ``[gen-gt]``, ...) to that
command alone and over the top level; flags on the command line over both. Keys are option names
without the dashes (``batch-size`` or ``batch_size``; ``class`` is ``classes``). An unknown key or
table is an error naming the file and the key. ``laptnet --config exp.toml --print-config COMMAND
...`` prints the options the command would run with, and where each comes from, and runs nothing.

The values become the commands' option defaults (click's ``default_map``), so they are parsed and
checked exactly like the same flags. A relative path in the file (an option that takes a path:
``dataroot``, ``gt``, ``out``, ``checkpoint``, ...) is relative to the file's folder, as mmdet3d and
Hydra read their configs, not to the folder the command runs in; a message about such a path says
which file and key it came from (:func:`path_note`).
"""

from __future__ import annotations

import json
from pathlib import Path

from laptnet_cli.errors import LaptnetError

#: Spellings a file may use for an option whose parameter has another name.
KEY_ALIASES = {"class": "classes"}
#: The paths config files gave, resolved against their folder, by the forms a message may show them in
#: (as joined, absolute, resolved): ``(file, key, as written)``. For :func:`path_note`.
FROM_FILE: dict = {}


def _name(key: str) -> str:
    name = key.replace("-", "_")
    return KEY_ALIASES.get(name, name)


def read_toml(path) -> dict:
    """The tables of a TOML file; LaptnetError naming the file when it is missing, unreadable or malformed."""
    import tomllib

    path = Path(path)
    try:
        return tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise LaptnetError(f"{path}: no such config file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise LaptnetError(f"{path}: cannot read ({getattr(exc, 'strerror', None) or exc})") from None
    except tomllib.TOMLDecodeError as exc:
        raise LaptnetError(f"{path}: malformed TOML ({exc})") from None


def file_relative(value, config, key: str):
    """``value`` (a path, or a list of paths) of ``key`` in the TOML file ``config``, a relative one joined to
    the file's folder (``~`` expanded); each one recorded for :func:`path_note`."""
    import os

    if isinstance(value, (list, tuple)):
        return [file_relative(v, config, key) for v in value]
    if not isinstance(value, str) or not value:
        return value
    path = Path(value).expanduser()
    if path.is_absolute():
        return str(path)
    joined = Path(config).parent / path
    for form in (joined, Path(os.path.abspath(joined)), joined.resolve()):
        FROM_FILE[str(form)] = (str(config), key, value)
    return str(joined)


def path_note(message: str) -> str:
    """What to add to an error ``message`` that names a path a config file gave relatively: where it came
    from, e.g. `` (exp.toml: dataroot = "data", relative to the file's folder)``; "" when none."""
    import re

    for form in sorted(FROM_FILE, key=len, reverse=True):  # the path itself or a file under it, whole
        if re.search(rf"(?<![\w.~/-]){re.escape(form)}(?![\w.~-])", message):
            config, key, written = FROM_FILE[form]
            return f" ({config}: {key} = {json.dumps(written)}, relative to the file's folder)"
    return ""


def read_experiment(path, commands: dict, paths: dict | None = None) -> dict:
    """``{command: {parameter: value}}`` from the file. ``commands``: {command name: {parameter names}};
    ``paths``: {command name: {parameters that take a path}}, whose relative values are relative to the file."""
    path = Path(path)
    paths = paths or {}
    data = read_toml(path)
    shared = {k: v for k, v in data.items() if not isinstance(v, dict)}
    tables = {k: v for k, v in data.items() if isinstance(v, dict)}
    every = set().union(*commands.values()) if commands else set()
    for key in shared:
        if _name(key) not in every:
            raise LaptnetError(f"{path}: unknown key '{key}' (no command has an option --{key.replace('_', '-')})")
    for table, keys in tables.items():
        if table not in commands:
            raise LaptnetError(f"{path}: unknown table [{table}] (commands: {', '.join(sorted(commands))})")
        for key in keys:
            if _name(key) not in commands[table]:
                raise LaptnetError(f"{path}: [{table}] unknown key '{key}' (laptnet {table} has no option "
                                   f"--{key.replace('_', '-')})")
    out = {}
    for command, names in commands.items():
        values = {_name(k): (k, v) for k, v in shared.items() if _name(k) in names}
        values.update({_name(k): (f"[{command}] {k}", v) for k, v in tables.get(command, {}).items()})
        values = {name: file_relative(v, path, key) if name in paths.get(command, ()) else v
                  for name, (key, v) in values.items()}
        if values:
            out[command] = values
    return out


def _toml_value(value) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (int, float)):
        return repr(value)
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    return json.dumps(str(value))  # a TOML basic string


def config_text(command: str, params: dict, sources: dict, later: dict) -> str:
    """The resolved options of ``command`` as a TOML table a ``--config`` file takes back.

    ``params``: {name: value} as parsed; ``sources``: {name: "flag" | "file" | "default"};
    ``later``: {name: value} for options the command resolves when it runs (train's None options
    take TrainConfig's defaults), shown with that value."""
    lines = [f"[{command}]"]
    for name, value in params.items():
        where = sources.get(name, "default")
        unset = value is None or (isinstance(value, (list, tuple)) and not value)
        if unset and later.get(name) is not None:
            value, where = later[name], "default"
        if value is None or (isinstance(value, (list, tuple)) and not value and where == "default"):
            lines.append(f"# {name} = (not set)")
            continue
        lines.append(f"{name} = {_toml_value(value)}  # {where}")
    return "\n".join(lines)
