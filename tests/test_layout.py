"""The package's shape: no import cycles between laptnet_cli's modules, the pipeline visible at the top.

Every import is read with ``ast``, also the ones deferred inside functions (a deferred import is
still a dependency; it only hides a cycle from Python's import machinery). An edge goes to the
module named, or to the package whose ``__init__`` defines the name. A module's implicit import
of its parent packages is not an edge (every module has it).
"""

import ast
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "laptnet_cli"


def _modules(package: Path) -> dict:
    """Module name -> path of every module of a package (subpackages by their ``__init__``)."""
    out = {}
    for path in sorted(package.rglob("*.py")):
        parts = list(path.relative_to(package.parent).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts.pop()
        out[".".join(parts)] = path
    return out


def import_graph(package: Path = PACKAGE) -> dict:
    """Module -> set of the package's modules it imports (anywhere in its body)."""
    modules = _modules(package)
    graph = {}
    for name, path in modules.items():
        is_package = path.name == "__init__.py"
        edges = set()
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Import):
                targets = [alias.name for alias in node.names]
            elif _dynamic_import(node):  # importlib.import_module("laptnet_cli.x"): an import all the same
                targets = [node.args[0].value]
            elif isinstance(node, ast.ImportFrom):
                if node.level:  # relative: resolve against this module's package
                    base = name.split(".") if is_package else name.split(".")[:-1]
                    base = base[: len(base) - (node.level - 1)]
                    module = ".".join(base + ([node.module] if node.module else []))
                else:
                    module = node.module or ""
                # `from pkg import sub` imports the submodule pkg.sub when there is one
                targets = [f"{module}.{a.name}" if f"{module}.{a.name}" in modules else module for a in node.names]
            else:
                continue
            for target in targets:
                while target and target not in modules:  # `import laptnet_cli.x.y` names a module; trim attributes
                    target = target.rpartition(".")[0]
                if target and target != name:
                    edges.add(target)
        graph[name] = edges
    return graph


def _dynamic_import(node) -> bool:
    """``importlib.import_module("laptnet_cli...")`` or ``__import__("laptnet_cli...")`` with a literal name."""
    if not isinstance(node, ast.Call) or not node.args or not isinstance(node.args[0], ast.Constant):
        return False
    func = node.func
    name = func.attr if isinstance(func, ast.Attribute) else func.id if isinstance(func, ast.Name) else ""
    return name in ("import_module", "__import__") and str(node.args[0].value).startswith("laptnet_cli")


def find_cycle(graph: dict):
    """One cycle as a list of modules (first == last), or None."""
    state, stack = {}, []

    def visit(node):
        state[node] = "open"
        stack.append(node)
        for nxt in sorted(graph.get(node, ())):
            if state.get(nxt) == "open":
                return stack[stack.index(nxt):] + [nxt]
            if nxt not in state:
                found = visit(nxt)
                if found:
                    return found
        stack.pop()
        state[node] = "done"
        return None

    for node in sorted(graph):
        if node not in state:
            found = visit(node)
            if found:
                return found
    return None


def test_the_import_graph_of_laptnet_cli_has_no_cycle():
    graph = import_graph()
    assert len(graph) > 20 and "laptnet_cli.gt.format" in graph["laptnet_cli.gt.stage"]
    cycle = find_cycle(graph)
    assert cycle is None, "import cycle: " + " -> ".join(cycle)


def test_the_cycle_finder_sees_deferred_imports(tmp_path):
    """The old gt.py <-> gt_reader.py pair: one import at the top, the other deferred into a function."""
    pkg = tmp_path / "laptnet_cli"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "gt.py").write_text("FORMAT = 1\n\ndef run():\n    from laptnet_cli.gt_reader import GroundTruth\n")
    (pkg / "gt_reader.py").write_text("from laptnet_cli.gt import FORMAT\n\nclass GroundTruth:\n    pass\n")
    graph = import_graph(pkg)
    assert graph["laptnet_cli.gt"] == {"laptnet_cli.gt_reader"}
    assert find_cycle(graph) == ["laptnet_cli.gt", "laptnet_cli.gt_reader", "laptnet_cli.gt"]
    (pkg / "gt.py").write_text("FORMAT = 1\n")
    assert find_cycle(import_graph(pkg)) is None


def test_the_top_level_reads_as_the_pipeline():
    """Shared basics, then one folder per stage in the order data flows; no stage left as a loose module."""
    entries = {p.name for p in PACKAGE.iterdir() if not p.name.startswith(("_", "."))}
    for stage in ("nuscenes", "synth", "gt", "depth"):
        assert (PACKAGE / stage / "__init__.py").exists(), stage
    # each command folder: its core, stage.py (the command) and, where it writes a format of its own, format.py
    # (train/ and imports/ write runs and checkpoints, whose formats are the basics run_folder.py and checkpoint.py)
    for stage in ("gt", "depth", "coverage", "eval", "export", "train", "imports"):
        assert (PACKAGE / stage / "stage.py").exists(), stage
    for stage in ("gt", "depth", "coverage", "eval", "export"):
        assert (PACKAGE / stage / "format.py").exists(), stage
    assert not {"gt.py", "gt_reader.py", "depth.py"} & entries
    assert {"cli.py", "errors.py", "conventions.py", "geometry.py", "frames.py", "preprocessing.py", "shards.py",
            "runtime.py"} <= entries


# --- allowed imports (design-notes: "allowed imports go downwards only") -------------------------
#: What a stage folder may import besides itself: model/ is torch code only (no module that reads or
#: writes files); batches/, coverage/ and eval/ feed or score models and never import train/.
FORBIDDEN = {
    "model": {"shards", "outputs", "runtime", "nuscenes", "synth", "gt", "depth", "coverage", "batches", "train",
              "eval", "viz", "demo", "verify", "info", "cli", "checkpoint", "device"},
    "batches": {"train", "eval", "cli", "demo", "viz", "verify"},
    "coverage": {"train", "cli", "demo", "viz", "verify"},
    "eval": {"train", "cli", "demo", "viz", "verify"},
}


def _part(module: str) -> str:
    """laptnet_cli.eval.stage -> 'eval'; laptnet_cli.device -> 'device'."""
    return module.split(".")[1] if "." in module else module


def forbidden_imports(graph: dict) -> list:
    """(module, imported module) pairs that break :data:`FORBIDDEN`."""
    return sorted((m, e) for m, edges in graph.items() for e in edges
                  if _part(e) in FORBIDDEN.get(_part(m), ()) and _part(e) != _part(m))


def private_imports(package: Path = PACKAGE) -> list:
    """``from laptnet_cli.x import _name``: a module leaning on another's private name."""
    found = []
    for path in sorted(package.rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.ImportFrom) and (node.module or "").startswith("laptnet_cli"):
                found += [f"{path.relative_to(package.parent)}: {node.module}.{a.name}" for a in node.names
                          if a.name.startswith("_") and not a.name.startswith("__")]
    return found


def test_imports_go_downwards_only():
    bad = forbidden_imports(import_graph())
    assert not bad, "imports that the layout forbids: " + ", ".join(f"{m} -> {e}" for m, e in bad)


def test_no_module_imports_another_modules_private_name():
    assert private_imports() == []


def test_the_import_rules_see_a_bad_import(tmp_path):
    """A deliberate bad import fails both rules (the rules are not vacuous)."""
    pkg = tmp_path / "laptnet_cli"
    for sub in ("model", "train", "eval"):
        (pkg / sub).mkdir(parents=True)
        (pkg / sub / "__init__.py").write_text("")
    (pkg / "__init__.py").write_text("")
    (pkg / "train" / "loop.py").write_text("def _step():\n    pass\n")
    (pkg / "model" / "net.py").write_text("def f():\n    from laptnet_cli.train.loop import _step\n")
    (pkg / "eval" / "stage.py").write_text("import laptnet_cli.train.loop\n")
    assert forbidden_imports(import_graph(pkg)) == [("laptnet_cli.eval.stage", "laptnet_cli.train.loop"),
                                                    ("laptnet_cli.model.net", "laptnet_cli.train.loop")]
    assert private_imports(pkg) == ["laptnet_cli/model/net.py: laptnet_cli.train.loop._step"]


# --- the shared basics (design-notes "Layout III") ------------------------------------------------
#: The modules and folders every command builds on. They import only each other (and the package's
#: ``__init__``), never a command folder, not even inside a function: a basic that reached up into a
#: command made eval, viz and verify refuse what only that command cares about (checkpoint.py once
#: checked every checkpoint's train_config with train/config.py). iou and regions are what eval, train
#: and coverage share; pictures what viz and train's --tensorboard draw.
BASICS = {"laptnet_cli", "checkpoint", "run_folder", "shards", "outputs", "runtime", "device", "conventions",
          "geometry", "frames", "preprocessing", "conditions", "experiment", "errors", "nuscenes", "model", "iou",
          "regions", "pictures"}


def basics_importing_commands(graph: dict) -> list:
    """(basic module, imported module) pairs where a basic imports anything but a basic."""
    return sorted((m, e) for m, edges in graph.items() for e in edges if _part(m) in BASICS and _part(e) not in BASICS)


def test_the_shared_basics_import_no_command():
    graph = import_graph()
    assert {"laptnet_cli.checkpoint", "laptnet_cli.model.encoder", "laptnet_cli.nuscenes.tables"} <= set(graph)
    bad = basics_importing_commands(graph)
    assert not bad, "basics that import a command: " + ", ".join(f"{m} -> {e}" for m, e in bad)


def test_the_basics_rule_sees_deferred_and_dynamic_imports(tmp_path):
    """checkpoint.py's old deferred import of train/config.py (inside a function, under a branch) and an
    importlib call are each caught; an import of another basic is not."""
    pkg = tmp_path / "laptnet_cli"
    for sub in ("train", "nuscenes"):
        (pkg / sub).mkdir(parents=True)
        (pkg / sub / "__init__.py").write_text("")
    (pkg / "__init__.py").write_text("")
    (pkg / "train" / "config.py").write_text("class TrainConfig:\n    pass\n")
    (pkg / "errors.py").write_text("class LaptnetError(Exception):\n    pass\n")
    (pkg / "checkpoint.py").write_text(
        "from laptnet_cli.errors import LaptnetError\n\n"
        "def check(data):\n    if data:\n        from laptnet_cli.train.config import TrainConfig\n")
    (pkg / "nuscenes" / "tables.py").write_text(
        "import importlib\n\ndef load():\n    return importlib.import_module('laptnet_cli.train')\n")
    assert basics_importing_commands(import_graph(pkg)) == [("laptnet_cli.checkpoint", "laptnet_cli.train.config"),
                                                            ("laptnet_cli.nuscenes.tables", "laptnet_cli.train")]
    (pkg / "checkpoint.py").write_text("def check(data):\n    from laptnet_cli.errors import LaptnetError\n")
    (pkg / "nuscenes" / "tables.py").write_text("")
    assert basics_importing_commands(import_graph(pkg)) == []
