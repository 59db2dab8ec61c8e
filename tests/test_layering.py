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
