"""The command line is built from the registries: analyses, router studies, router variants (issue 18).

Also: ``python -m qmsr_oracle`` runs the command line, and ``report all``
writes every file through the atomic helper (as every other output).
"""

from __future__ import annotations

import argparse
import pathlib
import re
import subprocess
import sys

import numpy as np
import pytest

from qmsr_oracle.analyses import ANALYSES
from qmsr_oracle.cli import build_parser
from qmsr_oracle.router.studies import ROUTER_ANALYSES
from qmsr_oracle.router.variants import DEFAULT_VARIANT, VARIANTS, get_variant, variant_of_option
from tests.cachegen import build_arrays, write_h5_cache


def _subparsers(parser):
    return next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))


def _option(parser, name):
    return next(a for a in parser._actions if name in a.option_strings)


def test_analyze_subcommands_and_their_help_come_from_the_registries():
    analyze = _subparsers(build_parser()).choices["analyze"]
    which = _subparsers(analyze)
    assert list(which.choices) == [*ANALYSES, *ROUTER_ANALYSES] == ["removal", "shapley", "complementarity",
                                                                     "transfer"]
    helps = {a.dest: a.help for a in which._choices_actions}
    for name, entry in {**ANALYSES, **ROUTER_ANALYSES}.items():
        assert helps[name] == entry.help
        assert which.choices[name].description == (entry.description or entry.help)
    assert not set(ANALYSES) & set(ROUTER_ANALYSES)


def test_train_variant_choices_help_and_default_come_from_variants():
    train = _subparsers(build_parser()).choices["train"]
    action = _option(train, "--variant")
    assert list(action.choices) == list(VARIANTS) and action.default == DEFAULT_VARIANT == "mask"
    for v in VARIANTS.values():
        assert f"{v.name} ({v.help})" in action.help


def test_variant_flags_and_the_report_options():
    # the behaviours the model, training, evaluation and the studies read (issue 11 §1)
    assert [v.name for v in VARIANTS.values() if v.per_sample] == ["shared"]
    assert [v.name for v in VARIANTS.values() if v.soft] == ["analysis"]
    assert variant_of_option("--shared").name == "shared" and variant_of_option("--analysis").name == "analysis"
    report = _subparsers(_subparsers(build_parser()).choices["report"]).choices["router"]
    for v in VARIANTS.values():
        if v.report_option is not None:
            assert f"`train --variant {v.name}`" in _option(report, v.report_option).help
    with pytest.raises(ValueError, match=re.escape("`--variant` must be one of mask, shared, analysis; found `x`")):
        get_variant("x")


def test_variants_import_no_torch():
    code = "import sys, qmsr_oracle.router.variants, qmsr_oracle.router.studies; print('torch' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


def test_python_m_qmsr_oracle_runs_the_command_line():
    pkg = subprocess.run([sys.executable, "-m", "qmsr_oracle", "analyze", "--help"], capture_output=True, text=True)
    cli = subprocess.run([sys.executable, "-m", "qmsr_oracle.cli", "analyze", "--help"], capture_output=True,
                         text=True)
    assert pkg.returncode == cli.returncode == 0
    assert pkg.stdout == cli.stdout and "transfer" in pkg.stdout
    bad = subprocess.run([sys.executable, "-m", "qmsr_oracle", "nope"], capture_output=True, text=True)
    assert bad.returncode == 2 and bad.stderr.count("\n") == 1


def test_report_all_writes_every_file_through_a_temporary_name(tmp_path, monkeypatch):
    """Each file of ``report all`` is written under ``.NAME.RANDOM.tmp`` and renamed (``qmsr_oracle._util.atomic``)."""
    from qmsr_oracle import load_stats
    from qmsr_oracle.reports.full import full_report

    rng = np.random.default_rng(5)
    arrays = build_arrays(rng, n_images=4, K=2, dim=8, n_queries=2, samples_per_image=2,
                          counts=rng.integers(4, 8, 4), split=False)
    cache = write_h5_cache(tmp_path / "cache.h5", arrays)
    stats = load_stats(cache)
    written = []
    for method in ("write_text", "write_bytes"):
        original = getattr(pathlib.Path, method)

        def record(self, data, *args, _original=original, **kwargs):
            written.append(self)
            return _original(self, data, *args, **kwargs)

        monkeypatch.setattr(pathlib.Path, method, record)
    out = tmp_path / "out"
    paths = full_report(stats, cache, out, shapley_permutations=4, split="all")
    monkeypatch.undo()
    assert written and all(re.fullmatch(r"\..+\.[0-9a-f]{12}\.tmp", p.name) for p in written), written
    assert all(p.is_file() for p in paths.values())
    assert sorted(p.name for p in out.iterdir() if p.name.startswith(".")) == []   # no temporary file left
