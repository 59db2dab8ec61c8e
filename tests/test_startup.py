"""Start-up: the command line imports heavy modules only where a command needs them.

Checked in a fresh interpreter (``sys.modules``): ``import qmsr_oracle.cli``
and ``qmsr-oracle --help`` load neither torch nor scipy nor h5py, and an
exact solve of a small cache loads neither torch nor scipy. The times are
measured in ``benchmarks/startup.py``, not asserted here.
"""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from tests.cachegen import build_arrays, write_h5_cache

HEAVY = ("torch", "scipy", "h5py", "matplotlib", "tqdm", "numba")


def _loaded_after(code: str) -> list[str]:
    probe = code + f"\nimport sys\nprint(sorted(m for m in {HEAVY!r} if m in sys.modules))"
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, check=True)
    return eval(out.stdout.strip().splitlines()[-1])  # noqa: S307 - our own repr


def test_importing_the_cli_imports_no_torch():
    assert "torch" not in _loaded_after("import qmsr_oracle.cli")
    assert _loaded_after("import qmsr_oracle.cli") == []


def test_help_loads_no_heavy_module():
    code = ("import contextlib, io, qmsr_oracle.cli as c\n"
            "with contextlib.redirect_stdout(io.StringIO()) as out:\n"
            "    try:\n        c.main(['--help'])\n    except SystemExit as e:\n        assert e.code == 0\n"
            "assert 'solve' in out.getvalue()")
    assert _loaded_after(code) == []


def test_exact_solve_of_a_small_cache_loads_no_torch_nor_scipy(tmp_path):
    path = write_h5_cache(tmp_path / "c.h5", build_arrays(np.random.default_rng(5), n_images=6))
    code = ("import contextlib, io, qmsr_oracle.cli as c\n"
            "with contextlib.redirect_stdout(io.StringIO()):\n"
            f"    assert c.main(['solve', '--cache', {str(path)!r}, '--space', 'unrestricted', '--quiet']) == 0")
    loaded = _loaded_after(code)
    assert "h5py" in loaded  # the probe sees the imports that did happen
    assert "torch" not in loaded and "scipy" not in loaded


def test_the_public_api_still_resolves():
    import qmsr_oracle

    for name in qmsr_oracle.__all__:
        assert getattr(qmsr_oracle, name) is not None
    with pytest.raises(AttributeError, match="no attribute 'nope'"):
        qmsr_oracle.nope  # noqa: B018
    assert set(qmsr_oracle.__all__) <= set(dir(qmsr_oracle))
