"""The package's import graph follows its layers (docs/architecture.md).

An AST walk over every module of src/ellipslepc sees every import, at the top of a file or inside
a function, and checks that:

* a module imports only from its own layer or lower ones (the LAYERS table below);
* the import graph of the package's modules has no cycle;
* the package's own modules are imported at the top of the file, never inside a function;
* no module imports another module's private names (``from .x import _y``) or uses them through
  a module alias (``x._y``).
"""
from __future__ import annotations

import ast
import pathlib

import pytest

SRC = pathlib.Path(__file__).resolve().parents[1] / "src" / "ellipslepc"

#: layer of each module or subpackage, bottom (0) to top; a module may import its own layer
#: and anything lower.  linalg sits beside relax (neither imports the other).
LAYERS = {
    "errors": 0, "interrupt": 0, "jitcache": 0, "parallel": 0, "version": 0,
    "core": 1, "memory": 1,
    "io": 2,
    "mechanics": 3,
    "relax": 4, "linalg": 4,
    "spectra": 5,
    "analysis": 6,
    "studies": 7,
    "cli": 8, "__main__": 8, "__init__": 9,
}


def module_name(path):
    rel = path.relative_to(SRC.parent).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def layer_of(mod):
    parts = mod.split(".")
    if len(parts) == 1:                  # the package's own __init__
        return LAYERS["__init__"]
    key = parts[1]
    assert key in LAYERS, f"{mod}: not in the LAYERS table of this test (add it)"
    return LAYERS[key]


def is_package(path):
    return path.name == "__init__.py"


def resolve(mod, path, node):
    """Absolute module names that an Import/ImportFrom node refers to (package ones only)."""
    out = []
    if isinstance(node, ast.Import):
        out = [a.name for a in node.names]
    else:
        if node.level:
            base = mod.split(".")
            if not is_package(path):
                base = base[:-1]
            base = base[: len(base) - (node.level - 1)]
            prefix = ".".join(base + ([node.module] if node.module else []))
        else:
            prefix = node.module or ""
        if prefix.startswith("ellipslepc"):
            for a in node.names:        # `from . import x` may name a submodule
                sub = f"{prefix}.{a.name}"
                out.append(sub if (SRC.parent / (sub.replace(".", "/") + ".py")).exists()
                           or (SRC.parent / sub.replace(".", "/")).is_dir() else prefix)
    return [m for m in out if m == "ellipslepc" or m.startswith("ellipslepc.")]


def collect():
    graph, local, private = {}, [], []
    for path in sorted(SRC.rglob("*.py")):
        mod = module_name(path)
        tree = ast.parse(path.read_text(), filename=str(path))
        deps = set()
        aliases = {}
        for node in ast.walk(tree):
            if isinstance(node, (ast.Import, ast.ImportFrom)):
                targets = resolve(mod, path, node)
                deps.update(t for t in targets if t != mod)
                if isinstance(node, ast.ImportFrom) and targets:
                    for a in node.names:
                        if a.name.startswith("_") and not a.name.startswith("__"):
                            private.append(f"{mod}: from {targets[0]} import {a.name}")
                        aliases[a.asname or a.name] = targets[0]
        for fn in ast.walk(tree):
            if isinstance(fn, (ast.FunctionDef, ast.AsyncFunctionDef)):
                for node in ast.walk(fn):
                    if isinstance(node, (ast.Import, ast.ImportFrom)) and resolve(mod, path, node):
                        local.append(f"{mod}:{node.lineno} (in {fn.name})")
        for node in ast.walk(tree):
            if isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name) \
                    and node.value.id in aliases and node.attr.startswith("_") \
                    and not node.attr.startswith("__"):
                private.append(f"{mod}: {node.value.id}.{node.attr}")
        graph[mod] = deps
    return graph, local, private


GRAPH, LOCAL, PRIVATE = collect()


def test_the_walk_sees_the_whole_package():
    assert len(GRAPH) > 40
    assert "ellipslepc.core.geometry" in GRAPH["ellipslepc.mechanics.potential"]


@pytest.mark.parametrize("mod", sorted(GRAPH))
def test_imports_go_down_the_layers(mod):
    up = [d for d in GRAPH[mod] if layer_of(d) > layer_of(mod)]
    assert not up, f"{mod} (layer {layer_of(mod)}) imports higher layers: {up}"


def test_no_import_cycle():
    state, stack, cycles = {}, [], []

    def visit(m):
        state[m] = 1
        stack.append(m)
        for d in sorted(GRAPH.get(m, ())):
            # a subpackage's __init__ re-exports its modules: importing the package means them
            if d not in GRAPH:
                continue
            if state.get(d) == 1:
                cycles.append(stack[stack.index(d):] + [d])
            elif d not in state:
                visit(d)
        stack.pop()
        state[m] = 2

    for m in sorted(GRAPH):
        if m not in state:
            visit(m)
    # a package __init__ importing its own submodules is not a cycle with them unless a
    # submodule imports the package back
    assert not cycles, "import cycles: " + "; ".join(" -> ".join(c) for c in cycles[:5])


def test_package_modules_are_imported_at_the_top():
    assert not LOCAL, "function-local imports of the package's own modules: " + ", ".join(LOCAL)


def test_no_module_uses_another_modules_private_names():
    assert not PRIVATE, "private names used across modules: " + ", ".join(PRIVATE)


def test_the_layer_check_fails_on_an_upward_import(tmp_path):
    """The walk itself: an upward import inside a function is found."""
    src = "def f():\n    from ..studies import runner\n"
    tree = ast.parse(src)
    node = [n for n in ast.walk(tree) if isinstance(n, ast.ImportFrom)][0]
    fake = SRC / "core" / "geometry.py"
    (target,) = resolve("ellipslepc.core.geometry", fake, node)
    assert target == "ellipslepc.studies.runner"
    assert layer_of(target) > layer_of("ellipslepc.core.geometry")
