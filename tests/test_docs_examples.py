"""The documentation's examples run as printed: ``docs/library.md`` as a doctest, and the README's
"Your own data" recipe (its Python block, then its three commands) from an empty folder."""

import doctest
import json
import re
import shlex
from pathlib import Path

import pytest

from qmsr_oracle.cli import main

ROOT = Path(__file__).resolve().parent.parent


def test_library_page_doctests(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    result = doctest.testfile(str(ROOT / "docs" / "library.md"), module_relative=False,
                              optionflags=doctest.ELLIPSIS, verbose=False, report=True)
    assert result.attempted >= 20, result
    assert result.failed == 0, result


def _section(text, heading):
    m = re.search(rf"^## {re.escape(heading)}\n(.*?)(?=^## )", text, flags=re.S | re.M)
    assert m, f"README has no section {heading!r}"
    return m.group(1)


def test_readme_own_data_recipe_runs(tmp_path, monkeypatch, capsys):
    section = _section((ROOT / "README.md").read_text(encoding="utf-8"), "Your own data")
    python = re.findall(r"```python\n(.*?)```", section, flags=re.S)
    shell = re.findall(r"```bash\n(.*?)```", section, flags=re.S)
    assert len(python) == 1 and len(shell) == 1
    commands = [line for line in shell[0].splitlines() if line.strip()]
    assert len(python[0].splitlines()) + len(commands) <= 14, "the recipe is meant to stay short"
    monkeypatch.chdir(tmp_path)
    exec(compile(python[0], "README.md", "exec"), {})
    assert (tmp_path / "my.h5").is_file()
    for line in commands:
        argv = shlex.split(line)
        assert argv[0] == "qmsr-oracle"
        assert main(argv[1:]) == 0, line
    out = capsys.readouterr().out
    assert "targets written to targets.h5" in out
    assert (tmp_path / "router" / "router.safetensors").is_file()
    table = out[out.index("split test"):]
    for row in ("Raw", "Uniform", "Router (ours)", "Oracle (exact unrestricted)"):
        assert re.search(rf"^{re.escape(row)}\s+\d\.\d{{4}}", table, flags=re.M), row
    config = json.loads((tmp_path / "router" / "config.json").read_text())
    assert config["experts"] == ["A", "B", "C"]


@pytest.mark.parametrize("heading", ["Set-up: two commands"])
def test_readme_setup_commands_are_cis(heading):
    """The README's test command is, character for character, the one `.ci/run` runs."""
    ci = (ROOT / ".ci" / "run").read_text(encoding="utf-8").splitlines()
    ci_cmd = ci[ci.index(next(line for line in ci if "keep identical" in line)) + 1]
    section = _section((ROOT / "README.md").read_text(encoding="utf-8"), heading)
    blocks = [b.strip() for b in re.findall(r"```bash\n(.*?)```", section, flags=re.S)]
    assert ci_cmd in blocks
    main_cmd = next(b for b in blocks if b != ci_cmd)
    assert main_cmd.endswith("qmsr-oracle solve --space single")
    assert main_cmd.split(" && ")[:2] == ci_cmd.split(" && ")[:2]
