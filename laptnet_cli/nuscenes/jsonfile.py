"""Reading the JSON files of a dataset (tables, maps, splits) with one-line errors."""

from __future__ import annotations

import gc
import json
from pathlib import Path

from laptnet_cli.errors import LaptnetError


def read_json(path: Path, expect: type, missing: str = "file missing"):
    """Parse ``path`` and check that its top level is an ``expect`` (list or dict).

    The cyclic GC is off while parsing: v1.0-trainval tables and real map expansions hold millions
    of small objects that it would otherwise rescan again and again.
    """
    path = Path(path)
    if not path.exists():
        raise LaptnetError(f"{path}: {missing}")
    try:
        raw = path.read_bytes()
        gc.disable()
        try:
            data = json.loads(raw)
        finally:
            gc.enable()
    except json.JSONDecodeError as exc:
        raise LaptnetError(f"{path}: malformed JSON ({exc.msg} at line {exc.lineno} column {exc.colno})") from None
    except UnicodeDecodeError:
        raise LaptnetError(f"{path}: not UTF-8 JSON") from None
    except OSError as exc:
        raise LaptnetError(f"{path}: cannot read ({exc.strerror})") from None
    if not isinstance(data, expect):
        wanted = "a JSON list of records" if expect is list else "a JSON object"
        raise LaptnetError(f"{path}: expected {wanted}, got {type(data).__name__}")
    return data
