"""The first runs of an install: while a kernel's machine code is not in numba's cache, batches too
small to pay for compiling it run the exact twin (the same bits); the command line starts the
compilation once in the background and says so; a foreground compile is announced first."""

import argparse
import os

import numpy as np
import pytest

import solvers._jit as jit
from qmsr_oracle import warmup
from qmsr_oracle.cli import _main


@pytest.fixture
def cold(tmp_path, monkeypatch):
    """An install with an empty numba cache folder and nothing compiled in this process."""
    monkeypatch.setenv("NUMBA_CACHE_DIR", str(tmp_path / "nb"))
    monkeypatch.delenv("QMSR_ORACLE_ASSUME_COMPILED", raising=False)
    monkeypatch.setattr(jit, "_COMPILED", set())
    monkeypatch.setattr(jit, "ON_COMPILE", None)
    entry = jit.COMPILED_MIN_SIZE["realise"]
    monkeypatch.setitem(jit.COMPILED_MIN_SIZE, "realise", entry._replace(module="solvers._first_run_probe"))
    return tmp_path


def _probe(tmp_path, monkeypatch):
    """A stand-in compiled module (never imported): its marker is what the policy reads."""
    src = tmp_path / "solvers" / "_first_run_probe.py"
    src.parent.mkdir()
    src.write_text("")
    import importlib.machinery

    spec = importlib.machinery.ModuleSpec("solvers._first_run_probe", None, origin=str(src))
    monkeypatch.setattr("importlib.util.find_spec", lambda name: spec if name == spec.name else None)
    return src


def test_a_kernel_not_compiled_runs_its_twin_below_the_paying_size(cold, monkeypatch):
    _probe(cold, monkeypatch)
    t = jit.COMPILED_MIN_SIZE["realise"]
    assert not jit.is_compiled("realise")
    assert jit.use_compiled(None, "realise", t.cold) is False          # would compile: the twin instead
    assert jit.use_compiled(None, "realise", t.cold - 1) is False
    assert jit.use_compiled(True, "realise", 1) is True                # forcing still forces
    monkeypatch.setenv("QMSR_ORACLE_ASSUME_COMPILED", "1")
    assert jit.use_compiled(None, "realise", t.cold) is True
    assert jit.use_compiled(None, "realise", t.cold - 1) is False      # the size rule as before


def test_the_marker_says_compiled_until_the_module_changes(cold, monkeypatch):
    src = _probe(cold, monkeypatch)
    jit.mark_compiled("realise")
    marker, stamp = jit.compiled_marker("realise")
    assert marker.is_file() and str(cold / "nb") in str(marker) and marker.read_text() == stamp
    monkeypatch.setattr(jit, "_COMPILED", set())
    assert jit.is_cached("realise") and jit.use_compiled(None, "realise", jit.COMPILED_MIN_SIZE["realise"].cold)
    os.utime(src, ns=(1, 1))                                            # the module edited since
    monkeypatch.setattr(jit, "_COMPILED", set())
    assert not jit.is_cached("realise") and not jit.is_compiled("realise")


def test_a_batch_that_pays_compiles_in_the_foreground_announced_once(cold, monkeypatch):
    _probe(cold, monkeypatch)
    calls = []
    monkeypatch.setattr(jit, "ON_COMPILE", lambda kernel, seconds: calls.append((kernel, seconds)))
    entry = jit.COMPILED_MIN_SIZE["realise"]
    monkeypatch.setitem(jit.COMPILED_MIN_SIZE, "realise", entry._replace(uncompiled=10 ** 6, seconds=3.0))
    assert jit.use_compiled(None, "realise", 10 ** 6 - 1) is False and calls == []
    assert jit.use_compiled(None, "realise", 10 ** 6) is True and calls == [("realise", 3.0)]
    assert jit.use_compiled(None, "realise", 10 ** 6) is True and len(calls) == 1


def test_the_command_line_starts_the_warm_up_once_and_says_so(cold, monkeypatch, capsys):
    _probe(cold, monkeypatch)
    started = []
    monkeypatch.setattr(warmup, "start_background", lambda: started.append(1) or len(started) == 1)
    args = argparse.Namespace(command="solve")
    _main.compiling(args)
    _main.compiling(args)
    err = capsys.readouterr().err.splitlines()
    assert len(started) == 2 and len(err) == 1
    assert err[0].startswith("qmsr-oracle: compiling the solver's kernels in the background, once per install")
    _main.compiling(argparse.Namespace(command="synth"))              # a command that solves nothing
    assert len(started) == 2 and capsys.readouterr().err == ""


def test_start_background_respects_the_switch_and_the_lock(cold, monkeypatch):
    _probe(cold, monkeypatch)
    spawned = []
    monkeypatch.setattr(warmup.subprocess, "Popen", lambda *a, **k: spawned.append(a))
    monkeypatch.setattr(warmup, "pending", lambda: ["realise"])
    monkeypatch.setattr(warmup, "_lock", lambda: cold / "nb" / "qmsr-warmup.lock")
    monkeypatch.setenv("QMSR_ORACLE_NO_WARMUP", "1")
    assert warmup.start_background() is False and spawned == []
    monkeypatch.delenv("QMSR_ORACLE_NO_WARMUP")
    assert warmup.start_background() is True and len(spawned) == 1
    assert warmup.start_background() is False and len(spawned) == 1   # one already started
    lock = cold / "nb" / "qmsr-warmup.lock"
    old = lock.stat().st_mtime - warmup.LOCK_SECONDS - 1
    os.utime(lock, (old, old))
    assert warmup.start_background() is True and len(spawned) == 2    # a stale lock: try again
    monkeypatch.setattr(warmup, "pending", lambda: [])
    assert warmup.start_background() is False                          # nothing to compile


def test_twin_and_compiled_paths_give_the_same_bits():
    """The premise of the policy, on one kernel end to end (the compiled tests cover each kernel)."""
    from solvers.ranking import descending_order

    rng = np.random.default_rng(5)
    scores = np.round(rng.random(5000), 2)  # many exact ties
    offsets = np.arange(0, 5001, 50)
    a = descending_order(scores, offsets, compiled=False)
    b = descending_order(scores, offsets, compiled=True)
    assert np.array_equal(a, b)
