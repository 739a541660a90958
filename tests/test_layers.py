"""The package's layer contract (docs/DESIGN.md): imports flow one way, from higher layers to lower.

    cli  ->  pipeline, training  ->  model, fusion, evaluation, viz  ->  data  ->  core

Every ``import`` in ``src/simplerecon`` is checked, those inside functions included. An import
inside a function must carry a comment on its line or the line above saying why it is lazy
(an optional extra, or keeping ``simplerecon --help`` fast).
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

SRC = Path(__file__).resolve().parents[1] / "src" / "simplerecon"

LAYERS: dict[str, int] = {
    "core": 0,
    "data": 1,
    "model": 2,
    "fusion": 2,
    "evaluation": 2,
    "viz": 2,
    "selfsup": 2,
    "sfm": 2,
    "pipeline": 3,
    "training": 3,
    "cli": 4,
}
# Top-level modules: the package entry (lazy API) and the shims of moved bottom-layer modules.
TOP_LEVEL = {"__init__": 5, "geometry": 0, "io": 0, "native": 0}


def _layer_of(module: str) -> tuple[str, int] | None:
    parts = module.split(".")
    if parts[0] != "simplerecon":
        return None
    if len(parts) == 1:
        return "__init__", TOP_LEVEL["__init__"]
    if parts[1] in LAYERS:
        return parts[1], LAYERS[parts[1]]
    if parts[1] in TOP_LEVEL:
        return parts[1], TOP_LEVEL[parts[1]]
    raise AssertionError(f"module {module} is in no layer; add its package to LAYERS in {__file__}")


def _module_name(path: Path) -> str:
    rel = path.relative_to(SRC.parent).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def _imports(path: Path):
    """(line, imported module, inside a function) for every import of the package in ``path``."""
    tree = ast.parse(path.read_text(), filename=str(path))
    mod = _module_name(path)
    package = mod if path.name == "__init__.py" else mod.rpartition(".")[0]
    inner: set[int] = set()
    for node in ast.walk(tree):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            for n in ast.walk(node):
                if isinstance(n, (ast.Import, ast.ImportFrom)):
                    inner.add(id(n))
    for n in ast.walk(tree):
        if isinstance(n, ast.Import):
            for a in n.names:
                yield n.lineno, a.name, id(n) in inner
        elif isinstance(n, ast.ImportFrom):
            if n.level:
                base = package.split(".")[: len(package.split(".")) - (n.level - 1)]
                target = ".".join(base + ([n.module] if n.module else []))
            else:
                target = n.module or ""
            if n.module is None or target == "simplerecon":  # from x import a, b: a, b may be modules
                for a in n.names:
                    sub = f"{target}.{a.name}"
                    is_module = (SRC.parent / sub.replace(".", "/")).is_dir() or (
                        SRC.parent / (sub.replace(".", "/") + ".py")
                    ).is_file()
                    yield n.lineno, sub if is_module else target, id(n) in inner
            else:
                yield n.lineno, target, id(n) in inner


SOURCES = sorted(SRC.rglob("*.py"))


def test_every_source_file_is_in_a_layer():
    for path in SOURCES:
        assert _layer_of(_module_name(path)) is not None


@pytest.mark.parametrize("path", SOURCES, ids=lambda p: str(p.relative_to(SRC)))
def test_no_module_imports_a_higher_layer(path: Path):
    name, rank = _layer_of(_module_name(path))
    bad = []
    for line, target, _ in _imports(path):
        other = _layer_of(target) if target.startswith("simplerecon") else None
        if other is not None and other[1] > rank:
            bad.append(f"{path.relative_to(SRC)}:{line} ({name}, layer {rank}) imports {target} (layer {other[1]})")
    assert not bad, "\n".join(bad)


def test_package_graph_has_no_cycle():
    edges: dict[str, set[str]] = {}
    for path in SOURCES:
        a = _layer_of(_module_name(path))[0]
        for _, target, _ in _imports(path):
            if target.startswith("simplerecon"):
                b = _layer_of(target)[0]
                if a != b and b not in TOP_LEVEL:
                    edges.setdefault(a, set()).add(b)

    def reach(start: str, goal: str, seen: set[str]) -> bool:
        for nxt in edges.get(start, ()):
            if nxt == goal or (nxt not in seen and reach(nxt, goal, seen | {nxt})):
                return True
        return False

    cycles = sorted(f"{a} <-> {b}" for a in edges for b in edges[a] if reach(b, a, {b}))
    assert not cycles, f"package cycles: {cycles}"


def _commented(lines: list[str], i: int) -> bool:
    """Line ``i`` (an import) has a comment, or the block of imports it belongs to follows a comment line."""
    if "#" in lines[i]:
        return True
    j = i - 1
    while j >= 0 and _part_of_import(lines[j]):
        j -= 1
    return j >= 0 and lines[j].strip().startswith("#")


def _part_of_import(line: str) -> bool:
    t = line.strip()
    return t.startswith(("from ", "import ")) or t == ")" or (t.endswith(",") and not t.startswith("#"))


@pytest.mark.parametrize("path", SOURCES, ids=lambda p: str(p.relative_to(SRC)))
def test_lazy_imports_say_why(path: Path):
    lines = path.read_text().splitlines()
    tree = ast.parse("\n".join(lines))
    bad = []
    for node in ast.walk(tree):
        if not isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            continue
        for n in ast.walk(node):
            if isinstance(n, (ast.Import, ast.ImportFrom)) and not _commented(lines, n.lineno - 1):
                bad.append(f"{path.relative_to(SRC)}:{n.lineno}: {lines[n.lineno - 1].strip()}")
    assert not bad, "imports inside functions without a comment saying why:\n" + "\n".join(sorted(set(bad)))


def test_a_higher_import_is_caught(tmp_path: Path):
    """The checker itself: a data module importing the pipeline is reported."""
    fake = SRC / "data" / "_layer_probe_tmp.py"
    fake.write_text("def f():\n    from simplerecon.pipeline import reconstruct  # lazy: probe\n")
    try:
        name, rank = _layer_of(_module_name(fake))
        found = [t for _, t, inner in _imports(fake) if _layer_of(t)[1] > rank and inner]
    finally:
        fake.unlink()
    assert found == ["simplerecon.pipeline"]


MAX_FUNCTION_LINES = 80


def test_functions_fit_in_a_head():
    """No function or method in ``src`` is longer than MAX_FUNCTION_LINES lines (docstring included)."""
    long = []
    for path in SOURCES:
        for n in ast.walk(ast.parse(path.read_text())):
            if isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef)):
                length = n.end_lineno - n.lineno + 1
                if length > MAX_FUNCTION_LINES:
                    long.append(f"{path.relative_to(SRC)}:{n.lineno} {n.name}: {length} lines")
    assert not long, "\n".join(long)
