"""The package's floors, read from its own imports (``ast``, nothing is imported).

    app (ankle_ocp.app, ankle_ocp.__main__)        the command line, workflow, session folder, report
      ↓
    stages: identification, trajectories, hil      (hil may use the other two's public API)
      ↓
    bottom: ankle_ocp (everything else)            the shared domain and the file formats

Dependencies point down only; no two files import each other, even through others (module-level
imports); an import inside a function is allowed only for an optional heavy dependency and says
so on its line: ``# local import: <reason>``. See docs/architecture.md.
"""
from __future__ import annotations

import ast
import functools
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("ankle_ocp", "identification", "trajectories", "hil")
STAGES = ("identification", "trajectories", "hil")
LOCAL_REASON = "# local import:"


def module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def source_files() -> dict[str, Path]:
    return {module_name(p): p for pkg in PACKAGES for p in sorted((ROOT / pkg).rglob("*.py"))}


MODULES = source_files()


def floor(module: str) -> str:
    top = module.split(".")[0]
    if top == "ankle_ocp":
        return "app" if module in ("ankle_ocp.app", "ankle_ocp.__main__") or module.startswith("ankle_ocp.app.") \
            else "bottom"
    return top


def _targets(module: str, node: ast.AST, is_package: bool) -> list[tuple[str, str | None]]:
    """(imported module of this project, imported name or None) for one import statement."""
    out: list[tuple[str, str | None]] = []
    if isinstance(node, ast.Import):
        out = [(a.name, None) for a in node.names]
    elif isinstance(node, ast.ImportFrom):
        base = node.module or ""
        if node.level:
            parts = module.split(".") if is_package else module.split(".")[:-1]
            parts = parts[:len(parts) - (node.level - 1)]
            base = ".".join(parts + ([base] if base else []))
        for a in node.names:
            sub = f"{base}.{a.name}"
            out.append((sub, None) if sub in MODULES else (base, a.name))
    return [(m, n) for m, n in out if m.split(".")[0] in PACKAGES]


@functools.lru_cache(maxsize=None)
def _imports(module: str):
    """Every import of a file: (target module, name, line number, function-local?, source lines)."""
    path = MODULES[module]
    text = path.read_text(encoding="utf-8")
    lines = text.splitlines()
    found = []

    def visit(node: ast.AST, local: bool) -> None:
        for child in ast.iter_child_nodes(node):
            if isinstance(child, (ast.Import, ast.ImportFrom)):
                found.append((child, local, lines[child.lineno - 1:child.end_lineno]))
            visit(child, local or isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda)))

    visit(ast.parse(text, filename=str(path)), False)
    return found


@functools.lru_cache(maxsize=None)
def _edges() -> dict[str, set[str]]:
    edges: dict[str, set[str]] = {m: set() for m in MODULES}
    for m, path in MODULES.items():
        for node, local, _ in _imports(m):
            if local:
                continue
            for target, _name in _targets(m, node, path.name == "__init__.py"):
                if target in MODULES and target != m:
                    edges[m].add(target)
    return edges


def _allowed(src: str, dst: str) -> bool:
    a, b = floor(src), floor(dst)
    if a == "app":
        return True
    if a == "bottom":
        return b == "bottom"
    if a == "hil":
        return b in ("bottom", "hil", "identification", "trajectories")
    return b in ("bottom", a)


def test_the_package_list_is_complete():
    assert {"ankle_ocp", "ankle_ocp.app", "ankle_ocp.app.cli", "identification", "trajectories", "hil"} <= set(MODULES)


def test_dependencies_point_down_the_floors():
    wrong = []
    for m, path in MODULES.items():
        for node, _local, _ in _imports(m):
            for target, name in _targets(m, node, path.name == "__init__.py"):
                if not _allowed(m, target):
                    wrong.append(f"{m} ({floor(m)}) imports {target} ({floor(target)}) at line {node.lineno}")
                elif floor(m) == "hil" and floor(target) in ("identification", "trajectories"):
                    private = [p for p in target.split(".") + ([name] if name else []) if p.startswith("_")]
                    if private:
                        wrong.append(f"{m} uses the private {'.'.join(private)} of {target} at line {node.lineno}")
    assert not wrong, "imports against the floors:\n" + "\n".join(wrong)


def _cycles(edges: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one file (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    out: list[list[str]] = []
    counter = [0]

    def strong(v: str) -> None:
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in sorted(edges[v]):
            if w not in index:
                strong(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in sorted(edges):
        if v not in index:
            strong(v)
    return out


def test_no_import_cycle_between_files():
    cycles = _cycles(_edges())
    assert not cycles, "files importing each other (through module-level imports):\n" + \
        "\n".join(" <-> ".join(c) for c in cycles)


def test_function_local_imports_say_why():
    silent = []
    for m in MODULES:
        for node, local, src in _imports(m):
            if local and not any(LOCAL_REASON in line and line.split(LOCAL_REASON, 1)[1].strip() for line in src):
                silent.append(f"{m} line {node.lineno}: {src[0].strip()}")
    assert not silent, (f"function-local imports without a '{LOCAL_REASON} <reason>' comment "
                        f"(move them to the top of the file):\n" + "\n".join(silent))


@pytest.mark.parametrize("stage", STAGES)
def test_stages_do_not_reach_the_application(stage):
    assert all(floor(t) != "app" for m in MODULES if floor(m) == stage for t in _edges()[m])
