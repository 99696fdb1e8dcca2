"""The code stays ruff- and mypy-clean (versions pinned in the test extras)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def test_ruff() -> None:
    res = subprocess.run([sys.executable, "-m", "ruff", "check", "fedrc_edge", "tests",
                          "benchmarks", "examples"], cwd=ROOT, capture_output=True, text=True)
    assert res.returncode == 0, res.stdout + res.stderr


def test_mypy() -> None:
    pytest.importorskip("mypy", reason="mypy is in the test extras")
    res = subprocess.run([sys.executable, "-m", "mypy"], cwd=ROOT, capture_output=True,
                         text=True, timeout=600)
    assert res.returncode == 0, res.stdout + res.stderr


def _package_imports() -> dict[str, set[str]]:
    """Module -> the package's modules it imports: every relative import, at module level,
    inside functions or under TYPE_CHECKING alike."""
    import ast

    pkg = ROOT / "fedrc_edge"
    mods = {}
    for p in sorted(pkg.rglob("*.py")):
        name = ".".join(p.relative_to(ROOT).with_suffix("").parts)
        mods[name.removesuffix(".__init__")] = p
    deps: dict[str, set[str]] = {m: set() for m in mods}
    for name, p in mods.items():
        here = name if p.name == "__init__.py" else name.rsplit(".", 1)[0]
        for node in ast.walk(ast.parse(p.read_text())):
            if not isinstance(node, ast.ImportFrom) or not node.level:
                continue
            parts = here.split(".")
            base = ".".join(parts[: len(parts) - node.level + 1] + ([node.module] or [])
                            if node.module else parts[: len(parts) - node.level + 1])
            subs = [f"{base}.{a.name}" for a in node.names if f"{base}.{a.name}" in mods]
            # `from . import sub` names submodules only: it runs no more of the package's
            # __init__ than importing any of its modules does
            hits = subs + ([base] if base in mods and len(subs) < len(node.names) else [])
            deps[name].update(h for h in hits if h not in (name, "fedrc_edge"))
    return deps


def test_no_import_cycles() -> None:
    """docs/architecture.md: imports point one way, type-only and lazy imports included
    (the package itself, whose names load lazily, is left out)."""
    deps = _package_imports()
    seen: dict[str, int] = {}
    stack: list[str] = []

    def visit(m: str) -> None:
        seen[m] = 1
        stack.append(m)
        for d in sorted(deps[m]):
            if seen.get(d) == 1:
                raise AssertionError("import cycle: " + " -> ".join(stack[stack.index(d):]
                                                                     + [d]))
            if d not in seen:
                visit(d)
        stack.pop()
        seen[m] = 2

    for m in sorted(deps):
        if m not in seen:
            visit(m)
    assert "fedrc_edge.runtime.work" in deps["fedrc_edge.vehicle_logs.fleet"]  # the parser sees it


# written by a program, not by hand (and checked against their source by their own tests)
GENERATED = {Path("fedrc_edge/formats/checkpoint_validator.py")}  # scripts/compile_schema.py


def test_no_function_body_over_60_lines() -> None:
    """docs/architecture.md: long orchestrations become named steps. A body is measured
    from its first statement (its docstring) to its end, so that a typer command's option
    declarations do not count."""
    import ast

    long = []
    for p in sorted((ROOT / "fedrc_edge").rglob("*.py")):
        if p.relative_to(ROOT) in GENERATED:
            continue
        for node in ast.walk(ast.parse(p.read_text())):
            if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
                lines = (node.end_lineno or node.lineno) - node.body[0].lineno + 1
                if lines > 60:
                    long.append(f"{p.relative_to(ROOT)}:{node.lineno} {node.name} ({lines})")
    assert not long, long


def test_no_module_over_700_lines_and_no_cli_module_over_400() -> None:
    """The map's second half (issue 29): small modules, one concept each."""
    sizes = {p.relative_to(ROOT): len(p.read_text().splitlines())
             for p in (ROOT / "fedrc_edge").rglob("*.py")}
    assert not {p: n for p, n in sizes.items() if n > 700}
    assert not {p: n for p, n in sizes.items() if p.parts[1] == "cli" and n > 400}
