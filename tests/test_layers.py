"""The package's shape as DESIGN.md draws it: a lower layer never imports a higher one, and no
policy family imports another (shared parts live in ``policies/components``).

Every ``import`` of every module counts, lazy ones inside functions included. The exceptions
that exist today are listed by file: a new one fails the test, and so does a listed one that is
gone (then strike it from the list).
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1] / "src" / "equimanip"
# lowest first (DESIGN.md, "Layers"); the top-level modules (cli.py, __main__.py) are "cli"
ORDER = ("io", "geometry", "reps", "nn", "testing", "envs", "data", "policies", "train", "eval",
         "bench", "serve", "view", "commands", "cli")  # fmt: skip
# (file, the higher layer it imports): to be moved to commands/ (issue: every command on one floor)
KNOWN_UPWARD = {("eval/cli.py", "serve")}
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


def test_no_import_runs_up_the_layers():
    found = set()
    for path in _sources():
        me = _layer(_module(path))
        if me is None:
            continue
        for target in _imports(path):
            them = _layer(target)
            if them is not None and ORDER.index(them) > ORDER.index(me):
                found.add((str(path.relative_to(ROOT)), them))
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
