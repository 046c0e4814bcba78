"""The layout keeps its promises: imports run down the pipeline, no cycles, small modules."""

from __future__ import annotations

import ast
import re
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "ehopt"
BASE = {"io", "progress", "cache"}  # utilities every layer may use
# subpackage -> the subpackages (and base modules) it may import, down the pipeline
ALLOWED = {
    "model": {"io"},
    "sim": {"model"} | BASE,
    "linear": {"model", "sim"} | BASE,
    "limit": {"model", "sim", "linear"} | BASE,
    "tuning": {"model", "sim", "linear", "limit"} | BASE,
    "mpc": {"model", "sim", "linear", "limit", "tuning"} | BASE,
    "uq": {"model", "sim", "linear", "limit", "tuning"} | BASE,
    "export": {"model", "sim", "linear", "limit", "tuning", "mpc"} | BASE,
    "report": {"model", "io"},  # reads saved results: no solver
    "design": {"model", "sim", "linear", "limit", "tuning", "report"} | BASE,
    "cli": None,  # anything
}
MAX_MODULE_LINES = 620
MAX_STUDY_LINES = 250


def _modules() -> dict[str, Path]:
    out = {}
    for path in PACKAGE.rglob("*.py"):
        rel = path.relative_to(ROOT).with_suffix("")
        parts = rel.parts[:-1] if rel.name == "__init__" else rel.parts
        out[".".join(parts)] = path
    return out


def _imports(path: Path) -> set[str]:
    """Every ``ehopt.*`` module imported anywhere in the file (also inside functions)."""
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            found |= {a.name for a in node.names if a.name.startswith("ehopt")}
        elif isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("ehopt"):
            if node.module == "ehopt":
                found |= {f"ehopt.{a.name}" for a in node.names}
            else:
                found.add(node.module)
    return found


def _layer(module: str) -> str | None:
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else None


def test_imports_run_down_the_pipeline():
    bad = []
    for name, path in _modules().items():
        layer = _layer(name)
        if layer not in ALLOWED or ALLOWED[layer] is None:
            continue
        for target in _imports(path):
            other = _layer(target)
            if other is not None and other != layer and other not in ALLOWED[layer]:
                bad.append(f"{name} imports {target}")
    assert not bad, "\n".join(sorted(bad))


def test_base_modules_import_no_subpackage():
    for base in BASE:
        assert not {t for t in _imports(PACKAGE / f"{base}.py") if _layer(t)}, base


def test_no_import_cycles_at_module_level():
    mods = _modules()

    def top_level(path: Path) -> set[str]:
        found = set()
        for node in ast.parse(path.read_text()).body:
            if isinstance(node, ast.ImportFrom) and node.module and node.module in mods:
                found.add(node.module)
                for a in node.names:  # `from ehopt.sim import hybrid` imports the submodule
                    if f"{node.module}.{a.name}" in mods:
                        found.add(f"{node.module}.{a.name}")
            elif isinstance(node, ast.Import):
                found |= {a.name for a in node.names if a.name in mods}
        return found

    graph = {m: top_level(p) - {m} for m, p in mods.items()}
    state: dict[str, int] = {}

    def visit(m: str, stack: list[str]) -> None:
        state[m] = 1
        for n in graph[m]:
            # a package's __init__ importing its own submodules is not a cycle
            if m == n.rsplit(".", 1)[0] or state.get(n) == 2:
                continue
            if state.get(n) == 1:
                pytest.fail(f"import cycle: {' -> '.join([*stack, m, n])}")
            visit(n, [*stack, m])
        state[m] = 2

    for m in graph:
        if state.get(m) != 2:
            visit(m, [])


def test_modules_and_studies_stay_small():
    long = [
        f"{p.relative_to(ROOT)} ({n})"
        for p in PACKAGE.rglob("*.py")
        if (n := len(p.read_text().splitlines())) > MAX_MODULE_LINES
    ]
    assert not long, f"modules over {MAX_MODULE_LINES} lines: {long}"
    studies = [
        f"{p.name} ({n})"
        for p in (ROOT / "studies").glob("*.py")
        if (n := len(p.read_text().splitlines())) > MAX_STUDY_LINES
    ]
    assert not studies, f"study scripts over {MAX_STUDY_LINES} lines: {studies}"


def test_every_subpackage_says_what_it_is_for_and_may_import():
    for init in PACKAGE.glob("*/__init__.py"):
        doc = ast.get_docstring(ast.parse(init.read_text()))
        assert doc and "May import:" in doc, init
    assert len(list(PACKAGE.glob("*.py"))) <= 4  # __init__, io, progress (+ at most one more)


def test_no_merge_conflict_markers_are_committed():
    """No tracked text file holds a leftover merge-conflict marker line."""
    tracked = subprocess.run(
        ["git", "ls-files"], cwd=ROOT, capture_output=True, text=True, check=True
    ).stdout.split()
    pattern = re.compile(r"^(<{7} |>{7} |={7}$)", flags=re.M)
    bad = []
    for name in tracked:
        path = ROOT / name
        if path.suffix not in {".py", ".md", ".toml", ".c", ".h", ".txt", ".js", ".css", ".html"}:
            continue
        if path.is_file() and pattern.search(path.read_text(errors="replace")):
            bad.append(name)
    assert not bad, f"merge-conflict markers in {bad}"


# The rotary servo's own names (its state, output and parameter names that no other family
# has): generic code says position, speed, the family's quantities instead. Only the
# family files (ehopt/model/families/) and the `rotary` subpackages of each stage use them.
ROTARY_ONLY_NAMES = {"theta_load", "p_load", "omega_m", "theta_m", "Vm", "Vc", "Kx"}
ROTARY_HOMES = ("ehopt/model/families/", "/rotary/")
# Modules outside those homes that still use rotary-only names, each with the reason it
# could not move yet (the aim is an empty dict):
ROTARY_NAMES_ALLOWED = {
    # the rotary minimum-time OCP, at this path because committed reports name
    # `ehopt.limit.time_optimal`; also holds ExactCheck / OBJECTIVES / OptimalControlError,
    # which `family_limit` shares
    "ehopt/limit/time_optimal.py",
    # the rotary linearisation, at this path because committed reports name
    # `ehopt.linear.linearization.loop_margins`; LinearPlant and Margins are generic
    "ehopt/linear/linearization.py",
}


def _identifiers(tree: ast.AST) -> set[str]:
    """Names the code itself uses: names, attributes, arguments, keywords, definitions."""
    found = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Name):
            found.add(node.id)
        elif isinstance(node, ast.Attribute):
            found.add(node.attr)
        elif isinstance(node, ast.arg) or isinstance(node, ast.keyword) and node.arg:
            found.add(node.arg)
        elif isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
            found.add(node.name)
        elif isinstance(node, ast.alias):
            found.add((node.asname or node.name).rsplit(".", 1)[-1])
    return found


def test_rotary_only_names_stay_in_the_rotary_files():
    """No module outside the family files and the `rotary` subpackages uses a rotary-only
    name as an identifier (strings and comments may still name the rotary quantities)."""
    bad, stale = [], []
    for path in sorted(PACKAGE.rglob("*.py")):
        rel = path.relative_to(ROOT).as_posix()
        if any(home in rel for home in ROTARY_HOMES):
            continue
        used = sorted(_identifiers(ast.parse(path.read_text())) & ROTARY_ONLY_NAMES)
        if used and rel not in ROTARY_NAMES_ALLOWED:
            bad.append(f"{rel}: {', '.join(used)}")
        elif not used and rel in ROTARY_NAMES_ALLOWED:
            stale.append(rel)
    assert not bad, "rotary-only names outside the rotary files:\n" + "\n".join(bad)
    assert not stale, f"allowed but clean now, drop from ROTARY_NAMES_ALLOWED: {stale}"
