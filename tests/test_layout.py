"""The layout contracts of the kernels: the equation table resolves, references stay off the hot path."""

from __future__ import annotations

import importlib
import re
import subprocess
import sys

import solvers


def test_every_function_in_the_equation_table_exists():
    # the table of solvers/__init__.py names kernels as ``module.name`` (or ``module`` for a
    # whole runner module); a renamed or moved kernel must not leave it stale
    doc = solvers.__doc__
    table = doc[doc.index("Eq.        what"):doc.index("Modules: ")]
    names = re.findall(r"``([a-z_]+(?:\.[A-Za-z_]+)*)``", table)
    assert len(names) >= 12, names
    missing = []
    for name in names:
        if name == "_torch" or name.startswith("qmsr_oracle."):
            continue
        module, _, attr = name.partition(".")
        mod = importlib.import_module(f"solvers.{module}")
        if attr and not hasattr(mod, attr):
            try:
                importlib.import_module(f"solvers.{name}")
            except ModuleNotFoundError:
                missing.append(name)
    assert missing == []


def test_reference_solvers_are_not_imported_by_the_hot_path():
    # topk.references (MILP, brute force) and convex_checks (cvxpy) are for the tests only,
    # like the style guide's convex_checks
    code = ("import sys, qmsr_oracle, qmsr_oracle.oracle, solvers.topk, solvers.surrogate; "
            "print(sorted(m for m in sys.modules if m in ('solvers.topk.references', "
            "'solvers.convex_checks', 'cvxpy')))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"


def test_every_subpackage_is_installed():
    """A non-editable install ships every package directory (the old explicit list missed router/ and analyses/)."""
    import pathlib
    import tomllib

    from setuptools import find_packages

    root = pathlib.Path(__file__).resolve().parents[1]
    conf = tomllib.loads((root / "pyproject.toml").read_text())["tool"]["setuptools"]
    if "packages" in conf and isinstance(conf["packages"], list):
        shipped = set(conf["packages"])
    else:
        shipped = set(find_packages(str(root), include=conf["packages"]["find"]["include"]))
    on_disk = {str(p.parent.relative_to(root)).replace("/", ".")
               for top in ("qmsr_oracle", "solvers") for p in (root / top).rglob("__init__.py")}
    assert on_disk <= shipped, f"not installed: {sorted(on_disk - shipped)}"
