"""The layers of the code, read from its imports (module level and inside functions alike).

- ``solvers/`` (pure kernels) never imports ``qmsr_oracle/`` (the domain);
- no import circle anywhere: a package's ``__init__`` re-exporting its own
  submodules is not a circle, everything else is;
- no module imports another module's private name (``_x``) across a package
  boundary: private names stay inside their package;
- ``qmsr_oracle/execution/`` and ``qmsr_oracle/_util/`` import nothing of the
  domain above them.
"""

from __future__ import annotations

import ast
import pathlib

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
TOPS = ("qmsr_oracle", "solvers")


def _modules(root=ROOT):
    mods = {}
    for top in TOPS:
        for p in sorted((root / top).rglob("*.py")):
            parts = list(p.relative_to(root).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            mods[".".join(parts)] = p
    return mods


def _imports(mods):
    """``{module: [(imported module, imported name or None, line)]}``, function-level imports included."""
    out = {}
    for m, p in mods.items():
        is_pkg = p.name == "__init__.py"
        found = []
        for node in ast.walk(ast.parse(p.read_text(), str(p))):
            if isinstance(node, ast.ImportFrom):
                if node.level:
                    base = m.split(".") if is_pkg else m.split(".")[:-1]
                    base = base[: len(base) - (node.level - 1)]
                    target = ".".join(base + ([node.module] if node.module else []))
                else:
                    target = node.module
                for a in node.names:
                    full = f"{target}.{a.name}"
                    found.append((full, None, node.lineno) if full in mods else (target, a.name, node.lineno))
            elif isinstance(node, ast.Import):
                found += [(a.name, None, node.lineno) for a in node.names]
        resolved = []
        for target, name, line in found:
            t = target
            while t and t not in mods:
                t = t.rpartition(".")[0]
            if t and t != m:
                resolved.append((t, name, line))
        out[m] = resolved
    return out


def _graph(mods, imports):
    def own_submodule(a, b):  # a package's __init__ re-exporting its own submodules
        return mods[a].name == "__init__.py" and b.startswith(a + ".")

    return {a: sorted({b for b, _, _ in edges if not own_submodule(a, b)}) for a, edges in imports.items()}


def find_cycles(graph) -> list[list[str]]:
    """Strongly connected components of more than one module (Tarjan), each sorted."""
    index, low, stack, on, out, counter = {}, {}, [], set(), [], [0]

    def visit(v):
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in graph.get(v, ()):
            if w not in index:
                visit(w)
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

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


MODS = _modules()
IMPORTS = _imports(MODS)


def test_the_scan_sees_the_package():
    # a scan that found nothing would pass every rule below
    assert {"qmsr_oracle.oracle._api", "qmsr_oracle.execution._map", "solvers.topk.search"} <= set(MODS)
    assert any(t == "qmsr_oracle.execution" for t, _, _ in IMPORTS["qmsr_oracle.oracle._api"])


def test_solvers_never_import_the_domain():
    back = [f"{m}:{line} imports {t}" for m, edges in IMPORTS.items() if m.startswith("solvers")
            for t, _, line in edges if t.startswith("qmsr_oracle")]
    assert back == []


def test_no_import_circle():
    assert find_cycles(_graph(MODS, IMPORTS)) == []


def test_the_cycle_finder_finds_a_circle_through_a_function_level_import(tmp_path):
    pkg = tmp_path / "qmsr_oracle"
    (pkg / "sub").mkdir(parents=True)
    (tmp_path / "solvers").mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "sub" / "__init__.py").write_text("from qmsr_oracle.sub.a import f\n")  # re-export: not a circle
    (pkg / "sub" / "a.py").write_text("def f():\n    from qmsr_oracle.b import g\n")
    (pkg / "b.py").write_text("from qmsr_oracle.sub.a import f\n")
    mods = _modules(tmp_path)
    assert find_cycles(_graph(mods, _imports(mods))) == [["qmsr_oracle.b", "qmsr_oracle.sub.a"]]
    (pkg / "sub" / "a.py").write_text("def f():\n    pass\n")
    mods = _modules(tmp_path)
    assert find_cycles(_graph(mods, _imports(mods))) == []


def _package(m: str) -> str:
    p = MODS[m]
    return m if p.name == "__init__.py" else m.rpartition(".")[0]


def test_no_private_name_crosses_a_package_boundary():
    bad = []
    for m, edges in IMPORTS.items():
        for t, name, line in edges:
            if name and name.startswith("_") and not name.startswith("__") and _package(t) != _package(m):
                bad.append(f"{m}:{line} imports {t}.{name}")
    assert bad == []


@pytest.mark.parametrize("low", ["qmsr_oracle.execution", "qmsr_oracle._util"])
def test_lower_layers_import_nothing_above_them(low):
    allowed = (low, "qmsr_oracle._util", "solvers")
    bad = [f"{m}:{line} imports {t}" for m, edges in IMPORTS.items() if m == low or m.startswith(low + ".")
           for t, _, line in edges if t.startswith("qmsr_oracle") and not t.startswith(allowed)
           and t != "qmsr_oracle"]
    assert bad == []


# ---------------------------------------------------------------------------
# benchmarks use the public API only

#: Benchmarks not yet on the public API, each with what it still reaches (remove an entry once it is).
BENCHMARK_EXCEPTIONS = {
    # times the exact solver's degenerate fallback and runs it switched off, by replacing
    # qmsr_oracle.oracle._exact._best_known: no public switch for the fallback exists yet
    "benchmarks/degenerate_cost.py",
}


def _private(dotted: str) -> bool:
    return any(part.startswith("_") and not part.startswith("__") for part in dotted.split("."))


def benchmark_private_uses(path: pathlib.Path) -> list[str]:
    """``"line: what"`` for every private name of ``qmsr_oracle``, ``solvers`` or another benchmark ``path`` reaches.

    Private: a module path with a ``_x`` part (``solvers._jit``,
    ``qmsr_oracle.oracle._exact``), a ``_x`` name imported from a module, or
    an attribute ``_x`` read or set on a name bound by such an import
    (``mod._helper``, ``setattr`` on a module aside). Imports inside
    functions count. The benchmarks' own helper modules (``benchmarks._common``
    and friends) are the package's and may be imported; their ``_x`` names may not.
    """
    tree = ast.parse(path.read_text(), str(path))
    bound, out = set(), []
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.module and not node.level:
            top = node.module.split(".")[0]
            if top in TOPS:
                if _private(node.module):
                    out.append(f"{node.lineno}: from {node.module} import ...")
            elif top != "benchmarks":
                continue
            for a in node.names:
                if a.name.startswith("_") and not a.name.startswith("__"):
                    out.append(f"{node.lineno}: from {node.module} import {a.name}")
                bound.add(a.asname or a.name)
        elif isinstance(node, ast.Import):
            for a in node.names:
                if a.name.split(".")[0] in TOPS:
                    if _private(a.name):
                        out.append(f"{node.lineno}: import {a.name}")
                    bound.add(a.asname or a.name.split(".")[0])
    for node in ast.walk(tree):
        if isinstance(node, ast.Attribute) and node.attr.startswith("_") and not node.attr.startswith("__"):
            base = node.value
            while isinstance(base, ast.Attribute):
                base = base.value
            if isinstance(base, ast.Name) and base.id in bound:
                out.append(f"{node.lineno}: {ast.unparse(node)}")
        elif (isinstance(node, ast.Call) and isinstance(node.func, ast.Name) and node.func.id in ("setattr", "getattr")
              and len(node.args) >= 2 and isinstance(node.args[0], ast.Name) and node.args[0].id in bound
              and isinstance(node.args[1], ast.Constant) and str(node.args[1].value).startswith("_")):
            out.append(f"{node.lineno}: {ast.unparse(node)}")
    return sorted(set(out), key=lambda s: int(s.split(":")[0]))


def test_benchmarks_use_the_public_api_only():
    files = sorted((ROOT / "benchmarks").glob("*.py"))
    assert len(files) > 20  # a scan that found nothing would pass
    bad = [f"{p.relative_to(ROOT)}:{use}" for p in files if str(p.relative_to(ROOT)) not in BENCHMARK_EXCEPTIONS
           for use in benchmark_private_uses(p)]
    assert bad == []
    # an exception that no longer reaches anything private is stale
    assert all(benchmark_private_uses(ROOT / name) for name in BENCHMARK_EXCEPTIONS)


def test_the_benchmark_scan_finds_every_kind_of_private_use(tmp_path):
    p = tmp_path / "bench.py"
    p.write_text("import solvers._jit as jit\n"
                 "from qmsr_oracle.oracle._exact import space_intervals\n"
                 "from solvers.topk import _discount_array, solve_top_k\n"
                 "import qmsr_oracle.router.train as train\n"
                 "from benchmarks.floor import _slabs\n"
                 "from benchmarks._common import machine\n"
                 "def f():\n"
                 "    import solvers.intervals._reference as ref\n"
                 "    train._schedule(1, 2, 0.1)\n"
                 "    setattr(train, '_x', 1)\n"
                 "    class C:\n"
                 "        def g(self):\n"
                 "            return self._h, machine._y\n")
    assert benchmark_private_uses(p) == [
        "1: import solvers._jit", "2: from qmsr_oracle.oracle._exact import ...",
        "3: from solvers.topk import _discount_array", "5: from benchmarks.floor import _slabs",
        "8: import solvers.intervals._reference", "9: train._schedule", "10: setattr(train, '_x', 1)",
        "13: machine._y"]
    p.write_text("import solvers.topk as topk\nfrom solvers import COMPILED_MIN_SIZE\n"
                 "from benchmarks._common import machine\nx = topk.solve_top_k_batch\n")
    assert benchmark_private_uses(p) == []
