"""The contracts of issue 23: what a journal, a lock, an output folder and an interruption promise.

1. A journal belongs to its command: ``--resume`` with any other input or
   option is refused in one line naming the option and both values.
2. One writer per output (a lock; the writer's pid in the manifest).
3. One generator of the default data.
4. Interruption says what it kept; a journal with no chunk is removed.
5. One folder rule: an output creates at most its last missing component.
6. Replacing an existing output says so on stderr.
7. Workers die with their parent (SIGKILL of a ``--jobs 2`` run).
"""

from __future__ import annotations

import json
import os
import pathlib
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

import qmsr_oracle.cli._common as cli_common
from qmsr_oracle.cli import main
from tests.cachegen import build_arrays, write_h5_cache
from tests.test_journal import chunk_files, killed_run

ROOT = pathlib.Path(__file__).resolve().parent.parent


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    d = tmp_path_factory.mktemp("contracts")
    arrays = build_arrays(np.random.default_rng(11), n_images=16, K=3, dim=16, samples_per_image=2, n_queries=6)
    return write_h5_cache(d / "c.h5", arrays)


def run(capsys, *argv):
    code = main([str(a) for a in argv])
    out = capsys.readouterr()
    return code, out.out, out.err


def solve_argv(cache, out, *extra):
    return ["solve", "--cache", cache, "--split", "all", "--out", out, "--chunk-size", "3", "--quiet", *extra]


# -- 1. a journal belongs to its command

@pytest.mark.parametrize("first,second,named", [
    (["--space", "single"], ["--space", "unrestricted"], "--space single, this run has --space unrestricted"),
    (["--space", "unrestricted"], ["--space", "unrestricted", "--experts", "E0,E1"],
     "--experts (none), this run has --experts E0,E1"),
    (["--space", "single", "--solver", "surrogate"], ["--space", "single", "--solver", "surrogate", "--seed", "3"],
     "--seed 0, this run has --seed 3"),
    (["--space", "single"], ["--space", "single", "--solver", "surrogate"],
     "--solver exact, this run has --solver surrogate"),
])
def test_resume_with_another_option_is_refused_naming_it(cache, tmp_path, capsys, first, second, named):
    out = tmp_path / "t.h5"
    assert killed_run(*solve_argv(cache, out, *first)).returncode == -9
    kept = chunk_files(tmp_path / "t.h5.journal")
    code, _, err = run(capsys, *solve_argv(cache, out, *second, "--resume"))
    assert code == 2 and len(err.strip().splitlines()) == 1, err
    assert named in err, err
    assert chunk_files(tmp_path / "t.h5.journal") == kept and not out.exists()


def test_manifest_records_every_input_and_the_version(cache, tmp_path, capsys, monkeypatch):
    out = tmp_path / "t.h5"
    assert killed_run(*solve_argv(cache, out, "--space", "single")).returncode == -9
    manifest = json.loads((tmp_path / "t.h5.journal" / "manifest.json").read_text())
    for key in ("input", "input_identity", "spaces", "solver", "experts", "split", "k", "rng", "options",
                "chunk_size", "version"):
        assert key in manifest, key
    assert isinstance(manifest["options"], dict) and manifest["spaces"] == ["single"]
    monkeypatch.setattr(cli_common, "__version__", "999.0")
    code, _, err = run(capsys, *solve_argv(cache, out, "--space", "single", "--resume"))
    assert code == 2 and f"qmsr-oracle version {manifest['version']}, this run has qmsr-oracle version 999.0" in err
