"""The package's shape as DESIGN.md draws it: a lower layer never imports a higher one, no
policy family imports another (shared parts live in ``policies/components``), no two modules of
one package import each other (directly or round a longer circle), and data does not import envs
(collecting demonstrations in the simulator is wired in ``commands/collect.py``).

Every ``import`` of every module counts, lazy ones inside functions included. Exceptions would
be listed by file in KNOWN_UPWARD (none are left): a new one fails the test, and so does a
listed one that is gone (then strike it from the list).
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1] / "src" / "equimanip"
# lowest first (DESIGN.md, "Layers"); the top-level modules (cli.py, __main__.py) are "cli"
ORDER = ("io", "geometry", "reps", "nn", "testing", "envs", "data", "policies", "train", "eval",
         "bench", "serve", "view", "commands", "cli")  # fmt: skip
# (file, the higher layer it imports): none since every command moved to commands/
KNOWN_UPWARD: set[tuple[str, str]] = set()
FAMILIES = tuple(
    p.name for p in (ROOT / "policies").iterdir() if p.is_dir() and (p / "__init__.py").exists()
    and p.name != "components"
)  # fmt: skip


def _module(path: Path) -> list[str]:
    parts = list(path.relative_to(ROOT.parent).with_suffix("").parts)
    return parts[:-1] if parts[-1] == "__init__" else parts


def _imports(path: Path) -> set[tuple[str, ...]]:
    """Every equimanip module (as a tuple of names) that ``path`` imports, or may import: for
    ``from pkg import name`` both ``pkg`` and ``pkg.name`` (``name`` may be a submodule)."""
    me = _module(path)
    package = me if path.name == "__init__.py" else me[:-1]
    out: set[tuple[str, ...]] = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            out |= {tuple(a.name.split(".")) for a in node.names}
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package[: len(package) - node.level + 1]
                target = base + (node.module.split(".") if node.module else [])
            else:
                target = (node.module or "").split(".")
            out.add(tuple(target))
            out |= {(*target, a.name) for a in node.names}
    return {m for m in out if m and m[0] == "equimanip"}


def _layer(module: tuple[str, ...] | list[str]) -> str | None:
    if len(module) < 2:
        return None  # `equimanip` itself: its __init__ re-exports, not a layer
    name = module[1]
    if name in ("cli", "__main__"):
        return "cli"
    return name if name in ORDER else None


def _sources() -> list[Path]:
    return sorted(ROOT.rglob("*.py"))


def test_the_scan_sees_the_package():
    files = _sources()
    assert len(files) > 100 and {"equibot", "e3flow", "equact", "dp", "dp3"} <= set(FAMILIES)
    # a lazy relative import inside a function is seen and resolved
    assert ("equimanip", "nn") in _imports(ROOT / "testing" / "_cases.py")


def _upward(paths: list[Path]) -> set[tuple[str, str]]:
    """(file, the higher layer it imports) for each import that runs up the layer order."""
    found = set()
    for path in paths:
        me = _layer(_module(path))
        if me is None:
            continue
        for target in _imports(path):
            them = _layer(target)
            if them is not None and ORDER.index(them) > ORDER.index(me):
                found.add((str(path.relative_to(ROOT)), them))
    return found


def test_no_import_runs_up_the_layers():
    found = _upward(_sources())
    assert found - KNOWN_UPWARD == set(), (
        f"imports up the layer order: {sorted(found - KNOWN_UPWARD)}"
    )
    assert KNOWN_UPWARD - found == set(), f"gone, strike from KNOWN_UPWARD: {KNOWN_UPWARD - found}"


@pytest.mark.parametrize("family", FAMILIES)
def test_no_family_imports_another(family):
    others = set(FAMILIES) - {family}
    bad = []
    for path in sorted((ROOT / "policies" / family).rglob("*.py")):
        for target in _imports(path):
            if len(target) >= 3 and target[1] == "policies" and target[2] in others:
                bad.append(f"{path.relative_to(ROOT)} -> {'.'.join(target)}")
    assert not bad, bad


def test_the_check_fails_on_a_family_importing_another(tmp_path, monkeypatch):
    """The scan is not vacuous: a module of one family importing a sibling is caught."""
    fake = tmp_path / "equimanip"
    (fake / "policies" / "alpha").mkdir(parents=True)
    (fake / "policies" / "beta").mkdir(parents=True)
    for p in ("policies/alpha", "policies/beta"):
        (fake / p / "__init__.py").write_text("")
    (fake / "policies" / "alpha" / "model.py").write_text("from ..beta.model import Net\n")
    monkeypatch.setattr(__import__(__name__), "ROOT", fake)
    got = _imports(fake / "policies" / "alpha" / "model.py")
    assert ("equimanip", "policies", "beta", "model") in got


def test_the_check_fails_on_an_import_up_the_layers(tmp_path, monkeypatch):
    """The upward scan is not vacuous: envs importing data (above it) and eval importing serve
    are caught, lazy or not; data importing envs runs down (test_data_does_not_import_envs)."""
    fake = tmp_path / "equimanip"
    for pkg in ("data", "envs", "eval", "serve"):
        (fake / pkg).mkdir(parents=True)
        (fake / pkg / "__init__.py").write_text("")
    (fake / "envs" / "tasks.py").write_text("def f():\n    from ..data import store\n")
    (fake / "data" / "collect.py").write_text("from ..envs import make\n")  # down: allowed
    (fake / "eval" / "cli.py").write_text("import equimanip.serve.client\n")
    monkeypatch.setattr(__import__(__name__), "ROOT", fake)
    got = _upward(sorted(fake.rglob("*.py")))
    assert got == {("envs/tasks.py", "data"), ("eval/cli.py", "serve")}


def _internal_graph(package: str) -> dict[str, set[str]]:
    """module -> the modules of the same package (one level, e.g. ``testing/check.py``) it
    imports; ``from . import name`` counts as importing the module ``name``."""
    base = ("equimanip", package)
    files = {p.stem: p for p in sorted((ROOT / package).glob("*.py")) if p.stem != "__init__"}
    graph: dict[str, set[str]] = {}
    for stem, path in files.items():
        graph[stem] = {
            t[2] for t in _imports(path) if len(t) >= 3 and t[:2] == base and t[2] in files
        } - {stem}
    return graph


def _circles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Every import circle of ``graph``, each once (as the path from its smallest member)."""
    out: list[list[str]] = []
    seen: set[frozenset[str]] = set()

    def walk(start: str, node: str, path: list[str]) -> None:
        for nxt in sorted(graph.get(node, ())):
            if nxt == start:
                key = frozenset(path)
                if key not in seen:
                    seen.add(key)
                    out.append([*path, start])
            elif nxt > start and nxt not in path:
                walk(start, nxt, [*path, nxt])

    for start in sorted(graph):
        walk(start, start, [start])
    return out


PACKAGES = sorted(p.name for p in ROOT.iterdir() if p.is_dir() and (p / "__init__.py").exists())


@pytest.mark.parametrize("package", PACKAGES)
def test_no_import_circle_inside_a_package(package):
    circles = _circles(_internal_graph(package))
    assert not circles, f"modules of {package}/ that import each other: {circles}"


def test_the_circle_check_finds_a_circle():
    assert _circles({"check": {"_cases"}, "_cases": {"check"}, "x": {"check"}}) == [
        ["_cases", "check", "_cases"]
    ]
    assert _circles({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == [["a", "b", "c", "a"]]
    assert _circles({"a": {"b"}, "b": set()}) == []


def test_data_does_not_import_envs():
    bad = sorted(
        f"{path.relative_to(ROOT)} -> {'.'.join(t)}"
        for path in sorted((ROOT / "data").rglob("*.py"))
        for t in _imports(path)
        if len(t) >= 2 and t[1] == "envs"
    )
    assert not bad, bad
