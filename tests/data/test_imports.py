"""The import graph of ``transloc3d.data``: no cycle, function-level imports included, and the
names that moved to ``layout`` still importable (as the same objects) from where they were."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

import transloc3d.data
from transloc3d.data import benchmark, dataset, layout, protocol


def _module_names(root: Path, package: str) -> dict[str, Path]:
    """Dotted name of every module under ``root`` (the directory of ``package``)."""
    out = {}
    for path in sorted(root.rglob("*.py")):
        parts = list(path.relative_to(root).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out[".".join([package, *parts])] = path
    return out


def _is_type_checking(node: ast.If) -> bool:
    t = node.test
    return (isinstance(t, ast.Name) and t.id == "TYPE_CHECKING") or (
        isinstance(t, ast.Attribute) and t.attr == "TYPE_CHECKING"
    )


def _imports(tree: ast.AST, module: str, is_package: bool) -> list[tuple[str, list[str]]]:
    """(module, names) of every import statement anywhere in ``tree``, inside functions too,
    but not under ``if TYPE_CHECKING:`` (it never runs); ``names`` is empty for ``import m``."""
    found: list[tuple[str, list[str]]] = []
    stack = [tree]
    while stack:
        node = stack.pop()
        if isinstance(node, ast.If) and _is_type_checking(node):
            stack.extend(node.orelse)
            continue
        if isinstance(node, ast.Import):
            found += [(a.name, []) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                here = module.split(".") if is_package else module.split(".")[:-1]
                anchor = here[: len(here) - (node.level - 1)]
                base = ".".join(anchor + ([base] if base else []))
            found.append((base, [a.name for a in node.names]))
        stack.extend(ast.iter_child_nodes(node))
    return found


def import_graph(root: Path, package: str) -> dict[str, set[str]]:
    """Edges from each module of ``package`` to the modules of ``package`` it imports:
    ``from a import b`` leads to ``a.b`` when that is a module, else to ``a``."""
    modules = _module_names(root, package)
    graph: dict[str, set[str]] = {}
    for name, path in modules.items():
        tree = ast.parse(path.read_text(), filename=str(path))
        targets = set()
        for base, names in _imports(tree, name, path.name == "__init__.py"):
            subs = [f"{base}.{n}" for n in names if f"{base}.{n}" in modules]
            targets.update(subs)
            if not names or len(subs) < len(names):
                targets.add(base)
        graph[name] = {t for t in targets if t in modules and t != name}
    return graph


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One cycle as [m0, m1, ..., m0], or None."""
    state: dict[str, int] = {}  # 1: on the current path, 2: finished
    path: list[str] = []

    def visit(m: str) -> list[str] | None:
        state[m] = 1
        path.append(m)
        for n in sorted(graph.get(m, ())):
            if state.get(n) == 1:
                return path[path.index(n) :] + [n]
            if n not in state:
                cycle = visit(n)
                if cycle:
                    return cycle
        path.pop()
        state[m] = 2
        return None

    for m in sorted(graph):
        if m not in state:
            cycle = visit(m)
            if cycle:
                return cycle
    return None


DATA_ROOT = Path(transloc3d.data.__file__).parent


def test_data_modules_import_one_another_without_a_cycle():
    graph = import_graph(DATA_ROOT, "transloc3d.data")
    assert find_cycle(graph) is None, " -> ".join(find_cycle(graph))
    # The layout module sits under the other three: it imports none of them.
    assert graph["transloc3d.data.layout"].isdisjoint(
        {"transloc3d.data.benchmark", "transloc3d.data.protocol", "transloc3d.data.dataset"}
    )
    assert "transloc3d.data.layout" in graph["transloc3d.data.benchmark"]
    assert "transloc3d.data.layout" in graph["transloc3d.data.protocol"]


def _write_package(root: Path, files: dict[str, str]) -> Path:
    pkg = root / "pkg"
    for rel, text in {"__init__.py": "", **files}.items():
        (pkg / rel).parent.mkdir(parents=True, exist_ok=True)
        (pkg / rel).write_text(text)
    return pkg


@pytest.mark.parametrize(
    "files",
    [
        # The shape the data modules had: a cycle closed only by a function-level import.
        {"a.py": "from pkg.b import f\n", "b.py": "def f():\n    from pkg.a import g\n"},
        # Relative imports and ``from package import module``.
        {
            "a.py": "from . import b\n",
            "b.py": "from .sub.c import x\n",
            "sub/c.py": "import pkg.a\n",
        },
    ],
)
def test_cycle_finder_sees_function_level_and_relative_imports(tmp_path, files):
    graph = import_graph(_write_package(tmp_path, files), "pkg")
    cycle = find_cycle(graph)
    assert cycle is not None and cycle[0] == cycle[-1] and len(cycle) >= 3


def test_cycle_finder_passes_a_chain_and_type_checking_imports(tmp_path):
    files = {
        "a.py": "from pkg.b import f\n",
        "b.py": "from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from pkg.a import g\n",
    }
    graph = import_graph(_write_package(tmp_path, files), "pkg")
    assert graph["pkg.a"] == {"pkg.b"} and graph["pkg.b"] == set()
    assert find_cycle(graph) is None


MOVED_TO_LAYOUT = {
    benchmark: [
        "PROTOCOL_FILE",
        "FolderSpec",
        "DatasetLayout",
        "OXFORD_LAYOUT",
        "INHOUSE_LAYOUT",
        "BUILTIN_LAYOUTS",
        "DATASET_ALIASES",
        "canonical_dataset",
        "dataset_layout",
        "read_json",
    ],
    protocol: [
        "ALL_BUT_LAST",
        "Region",
        "in_regions",
        "RunSpec",
        "TrainingSource",
        "TrainingSetting",
        "TestSetting",
        "DatasetProtocol",
        "load_protocol_file",
        "write_protocol_file",
        "dataset_protocol",
        # Benchmark names that were reachable here through protocol's own imports.
        "PROTOCOL_FILE",
        "DatasetLayout",
        "FolderSpec",
        "canonical_dataset",
        "read_json",
    ],
}


@pytest.mark.parametrize("module", list(MOVED_TO_LAYOUT), ids=lambda m: m.__name__)
def test_moved_names_are_the_same_objects_where_they_were(module):
    for name in MOVED_TO_LAYOUT[module]:
        assert getattr(module, name) is getattr(layout, name), name
    # Classes defined once, so isinstance holds whichever module a caller imported them from.
    assert protocol.DatasetLayout is benchmark.DatasetLayout
    assert protocol.Benchmark is benchmark.Benchmark
    assert dataset.read_bin is benchmark.read_bin


def test_protocol_and_benchmark_import_without_torch():
    # Why TrainingTuples.dataset imports the torch Dataset lazily: preparing tuples and the
    # synthetic city need no torch, and spawned worker processes would each pay its import.
    code = (
        "import sys, transloc3d.data.protocol, transloc3d.data.benchmark; "
        "sys.exit('torch' in sys.modules)"
    )
    assert subprocess.run([sys.executable, "-c", code]).returncode == 0
