"""The import graph of ``gsc_replay`` (docs/layout.md, the layers): no cycles, nothing imports upward.

Every ``import`` statement counts, at module level or inside a function (a function-level import is
still a dependency; it only runs later). The graph is read from the source with :mod:`ast`, so the
tests see the checkout's files, not whatever an environment happens to have installed.

Deferred imports (an ``import`` inside a function): no lazy import may hide a cycle. One is allowed only

(a) for a heavy or optional third-party dependency (:data:`HEAVY_OPTIONAL`: torch, pybullet, gymnasium,
    ray, stable_baselines3, matplotlib, pandas, pyarrow, foxglove, websockets, pinocchio, example_robot_data), marked
    ``# noqa: PLC0415 - <reason>``; or
(c) of numpy in a module that runs before numpy is loaded (:data:`BEFORE_NUMPY`: ``gsc_replay.numerics``, which
    fixes numpy's CPU dispatch at ``import gsc_replay``); or
(b) in the CLI layer (:data:`CLI_MODULES`: ``gsc_replay.cli``, ``gsc_replay.cliopts``), where each command
    loads its own library on demand so that ``gsc-replay --help`` and ``inspect`` stay cheap; ruff's
    PLC0415 is switched off for these files in pyproject.toml, and the graph above counts these imports
    anyway, so they cannot hide a cycle or an upward import.

Everything else is imported at the top of its module.
"""

from __future__ import annotations

import ast
import io
import os
import subprocess
import sys
import tokenize
from concurrent.futures import ThreadPoolExecutor
from importlib.util import find_spec
from pathlib import Path

import pytest

# --- the layer table: the one place that says what may import what ---------------------------------------------
LAYERS: tuple[tuple[str, tuple[str, ...]], ...] = (
    # (layer, module prefixes), bottom first: a module may import its own layer and the layers listed before it.
    ("robot", ("gsc_replay.robot",)),
    ("logs", ("gsc_replay.logs",)),
    ("sim", ("gsc_replay.sim",)),
    ("env", ("gsc_replay.env", "gsc_replay.replay", "gsc_replay.gym")),  # gsc_replay.gym: the Gymnasium adapter
    ("policies", ("gsc_replay.policies",)),
    ("study", ("gsc_replay.study",)),
    ("cli", ("gsc_replay.cli", "gsc_replay.cliopts", "gsc_replay.__main__")),
)
BASE: tuple[str, ...] = (
    # Importable by every module; they import only each other.
    "gsc_replay", "gsc_replay.errors", "gsc_replay.fsutil", "gsc_replay.config", "gsc_replay.provenance",
    "gsc_replay.results", "gsc_replay.configio", "gsc_replay.seedset", "gsc_replay.executors",
    "gsc_replay.numerics", "gsc_replay.loaders",
)
RECORDERS = "gsc_replay.recorders"
"""The PyBullet physical twin (the folder ``recorders/``, installed as ``gsc_replay.recorders``); outside the line."""
RECORDERS_MAY_IMPORT: tuple[str, ...] = (*BASE, "gsc_replay.robot", "gsc_replay.logs", RECORDERS)
"""The base modules (``gsc_replay`` itself for ``__version__``), robot, logs and the recorders' own modules."""
RECORDERS_IMPORTED_BY: tuple[str, ...] = ("gsc_replay.cli", "gsc_replay.study")
HEAVY_OPTIONAL: tuple[str, ...] = ("torch", "pybullet", "gymnasium", "ray", "stable_baselines3", "matplotlib", "pandas",
                                   "pyarrow", "foxglove", "websockets", "pinocchio", "example_robot_data")
"""Heavy or optional third-party dependencies: the imports any module may defer into a function (rule (a))."""
BEFORE_NUMPY: tuple[str, ...] = ("gsc_replay.numerics",)
"""Modules that run at ``import gsc_replay`` before numpy is loaded (they fix its CPU dispatch): they import numpy
only inside the functions that need it (rule (c))."""
CLI_MODULES: tuple[str, ...] = ("gsc_replay.cli", "gsc_replay.cliopts")
"""The CLI layer, which may also defer importing the library a command runs (rule (b))."""

ROOT = Path(__file__).resolve().parents[1]
PACKAGE_DIRS: dict[str, Path] = {"gsc_replay": ROOT / "gsc_replay", RECORDERS: ROOT / "recorders"}


def _modules() -> dict[str, Path]:
    """Module name -> source file, for every module of the package (the recorders included)."""
    out = {}
    for package, folder in PACKAGE_DIRS.items():
        for path in sorted(folder.rglob("*.py")):
            rel = path.relative_to(folder).with_suffix("")
            parts = [p for p in rel.parts if p != "__init__"]
            out[".".join([package, *parts])] = path
    return out


MODULES = _modules()


def _is_package(name: str) -> bool:
    return MODULES[name].name == "__init__.py"


def _imports(name: str) -> list[tuple[int, str]]:
    """``(line, imported gsc_replay module)`` of every import statement in module ``name``."""
    tree = ast.parse(MODULES[name].read_text(), str(MODULES[name]))
    package = name if _is_package(name) else name.rpartition(".")[0]
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - node.level + 1]
                base_name = ".".join(base + ([node.module] if node.module else []))
            else:
                base_name = node.module or ""
            # `from pkg import sub` imports the submodule pkg.sub; `from pkg import name` imports pkg
            targets = [f"{base_name}.{a.name}" if f"{base_name}.{a.name}" in MODULES else base_name
                       for a in node.names]
        else:
            continue
        for imported in targets:
            target = imported
            while target not in MODULES and "." in target:  # `import gsc_replay.x.y` of a non-module: its package
                target = target.rpartition(".")[0]
            if target in MODULES and target != name and (node.lineno, target) not in out:
                out.append((node.lineno, target))
    return sorted(out)


GRAPH: dict[str, list[tuple[int, str]]] = {name: _imports(name) for name in MODULES}


def _where(name: str, line: int) -> str:
    return f"{MODULES[name].relative_to(ROOT)}:{line}"


def _layer(name: str) -> int | None:
    """Index of the module's layer in LAYERS (longest matching prefix), None for base modules and recorders."""
    best, rank = -1, None
    for i, (_, prefixes) in enumerate(LAYERS):
        for prefix in prefixes:
            if (name == prefix or name.startswith(prefix + ".")) and len(prefix) > best:
                best, rank = len(prefix), i
    return rank


def _under(name: str, prefixes: tuple[str, ...]) -> bool:
    return any(name == p or name.startswith(p + ".") for p in prefixes)


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan), each sorted."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    out: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            scc = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                scc.append(w)
                if w == v:
                    break
            if len(scc) > 1:
                out.append(sorted(scc))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def test_the_table_covers_every_module():
    unplaced = [n for n in MODULES if n not in BASE and not _under(n, (RECORDERS,)) and _layer(n) is None]
    assert not unplaced, f"modules in no layer of LAYERS (add them to the table): {unplaced}"


def test_import_graph_has_no_cycle():
    cycles = _cycles({name: {t for _, t in edges} for name, edges in GRAPH.items()})
    lines = []
    for scc in cycles:
        members = set(scc)
        lines += [f"  {_where(a, line)}: {a} -> {b}" for a in scc for line, b in GRAPH[a] if b in members]
    assert not cycles, "import cycles:\n" + "\n".join(f"  {' <-> '.join(c)}" for c in cycles) + "\n" + "\n".join(lines)


def _layer_violation(a: str, b: str) -> str | None:
    """Why module ``a`` may not import ``b``, or None when it may."""
    if _under(b, (RECORDERS,)) and not _under(a, (RECORDERS, *RECORDERS_IMPORTED_BY)):
        return f"only {', '.join(RECORDERS_IMPORTED_BY)} may import the recorders"
    if _under(a, (RECORDERS,)):
        ok = any(b == p or (p != "gsc_replay" and b.startswith(p + ".")) for p in RECORDERS_MAY_IMPORT)
        return None if ok else "the recorders may import only the base modules, robot and logs"
    if b in BASE:
        return None
    if a in BASE:
        return "a base module may import only base modules"
    la, lb = _layer(a), _layer(b)
    if la is not None and lb is not None and lb > la:
        return f"upward: {LAYERS[la][0]} imports {LAYERS[lb][0]}"
    return None


def test_nothing_imports_upward():
    bad = []
    for a, edges in GRAPH.items():
        for line, b in edges:
            why = _layer_violation(a, b)
            if why:
                bad.append(f"  {_where(a, line)}: {a} -> {b} ({why})")
    assert not bad, "imports against the layers (docs/layout.md):\n" + "\n".join(bad)


def _import_alone(name: str) -> tuple[str, int, str]:
    code = f"import importlib; m = importlib.import_module({name!r}); print(m.__file__)"
    run = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=300,
                         env={**os.environ, "PYTHONWARNINGS": "ignore"}, check=False)
    return name, run.returncode, (run.stdout.strip().splitlines() or [""])[-1] if run.returncode == 0 else run.stderr


def test_every_module_imports_alone():
    """Each module imports in a fresh interpreter, so none relies on another having been imported first."""
    names = [n for n in MODULES if not (_under(n, (RECORDERS,)) and find_spec("pybullet") is None)]
    if len(names) < len(MODULES):
        pytest.skip("pybullet is not installed (the `sim` extra); the recorders cannot be imported")
    with ThreadPoolExecutor(max_workers=2) as pool:  # two interpreters at a time: CI machines are small
        results = list(pool.map(_import_alone, names))
    failed = [f"{name}:\n{out.strip().splitlines()[-1] if out.strip() else ''}" for name, rc, out in results if rc]
    assert not failed, "modules that do not import on their own:\n" + "\n".join(failed)
    elsewhere = [f"{name}: {out}" for name, rc, out in results
                 if not rc and Path(out).resolve() != MODULES[name].resolve()]
    assert not elsewhere, ("modules imported from another checkout (reinstall with `pip install -e .` here):\n"
                           + "\n".join(elsewhere))


def _noqa_lines(path: Path) -> list[int]:
    """Lines of ``path`` with a ``# noqa`` comment that names PLC0415."""
    out = []
    for tok in tokenize.generate_tokens(io.StringIO(path.read_text()).readline):
        if tok.type == tokenize.COMMENT and "noqa" in tok.string and "PLC0415" in tok.string:
            out.append(tok.start[0])
    return out


def _imported_names(stmt: ast.Import | ast.ImportFrom) -> list[str]:
    """The modules an import statement names (``"."`` for a relative import)."""
    if isinstance(stmt, ast.Import):
        return [a.name for a in stmt.names]
    return ["."] if stmt.level else [stmt.module or "."]


def _deferred_imports(tree: ast.Module) -> list[ast.Import | ast.ImportFrom]:
    """Import statements inside a function (at any depth), in line order."""
    out: list[ast.Import | ast.ImportFrom] = []
    for fn in ast.walk(tree):
        if isinstance(fn, ast.FunctionDef | ast.AsyncFunctionDef | ast.Lambda):
            out += [n for n in ast.walk(fn) if isinstance(n, ast.Import | ast.ImportFrom) and n not in out]
    return sorted(out, key=lambda n: n.lineno)


def _heavy_optional(stmt: ast.Import | ast.ImportFrom, name: str = "") -> bool:
    allowed = HEAVY_OPTIONAL + (("numpy",) if name in BEFORE_NUMPY else ())
    return all(m.split(".")[0] in allowed for m in _imported_names(stmt))


def test_deferred_imports_follow_the_rule():
    """An import inside a function is of a heavy optional dependency (a), or in the CLI layer (b)."""
    bad = []
    for name, path in MODULES.items():
        if name in CLI_MODULES:
            continue
        for stmt in _deferred_imports(ast.parse(path.read_text())):
            if not _heavy_optional(stmt, name):
                bad.append(f"  {_where(name, stmt.lineno)}: {ast.unparse(stmt)}")
    assert not bad, ("deferred imports of modules that are not heavy or optional dependencies "
                     f"({', '.join(HEAVY_OPTIONAL)}) outside the CLI layer; import them at the top:\n"
                     + "\n".join(bad))


def test_noqa_plc0415_marks_a_heavy_optional_import():
    """``# noqa: PLC0415`` sits on an import, of torch, pybullet, gymnasium, ray, SB3, matplotlib, pandas, pyarrow."""
    bad = []
    for name, path in MODULES.items():
        lines = _noqa_lines(path)
        if not lines:
            continue
        imports = [n for n in ast.walk(ast.parse(path.read_text())) if isinstance(n, ast.Import | ast.ImportFrom)]
        for line in lines:
            stmt = next((n for n in imports if n.lineno <= line <= (n.end_lineno or n.lineno)), None)
            if stmt is None:
                bad.append(f"  {_where(name, line)}: noqa PLC0415 on a line without an import")
            elif not _heavy_optional(stmt, name):
                bad.append(f"  {_where(name, line)}: {ast.unparse(stmt)}")
    assert not bad, ("# noqa: PLC0415 on imports that are not heavy or optional dependencies "
                     f"({', '.join(HEAVY_OPTIONAL)}):\n" + "\n".join(bad))


LONG_FUNCTIONS: dict[str, tuple[str, int]] = {
    "gsc_replay.policies.ppdqn.train": ("the training slot loop", 148),
    "gsc_replay.replay.replay": ("the replay slot loop", 133),
    "gsc_replay.replay.replay_episodes": ("the batched replay slot loop", 85),
    "gsc_replay.study.sweep._run_task": ("the sweep's stages of one task", 155),
}
"""The functions still over the limit, with their length today: the slot loops and the sweep's task stages, which
the one rollout engine and the stage cache replace (none may grow; a new function over the limit fails)."""


def _max_function_lines() -> int:
    import tomllib  # noqa: PLC0415 - only this test reads pyproject.toml

    return int(tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["gsc-replay"]["architecture"]
               ["max-function-lines"])


def test_no_function_is_longer_than_the_limit():
    """Every function of gsc_replay (its def to its last line, docstring included) is at most the limit set in
    pyproject.toml ([tool.gsc-replay.architecture]), except the ones :data:`LONG_FUNCTIONS` names, which may not
    grow past their length today either."""
    limit = _max_function_lines()
    bad, seen = [], set()
    for name, path in MODULES.items():
        if not name.startswith("gsc_replay.") or name.startswith(RECORDERS):
            continue
        for node in ast.walk(ast.parse(path.read_text())):
            if not isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
                continue
            n = (node.end_lineno or node.lineno) - node.lineno + 1
            key = f"{name}.{node.name}"
            if key in LONG_FUNCTIONS:
                seen.add(key)
                if n > LONG_FUNCTIONS[key][1]:
                    bad.append(f"  {_where(name, node.lineno)}: {node.name} has grown to {n} lines")
            elif n > limit:
                bad.append(f"  {_where(name, node.lineno)}: {node.name} is {n} lines (limit {limit})")
    assert not bad, "functions over the length limit:\n" + "\n".join(bad)
    assert seen == set(LONG_FUNCTIONS), f"no longer present, remove from LONG_FUNCTIONS: {set(LONG_FUNCTIONS) - seen}"
