"""Journal and ``--resume`` (issue 12 §5): a killed run resumes to the very output of an uninterrupted one.

* A run is killed with SIGKILL right after its first journalled chunk (in a
  subprocess: the journal writer is wrapped to kill its own process once the
  chunk file is in place); nothing is left at the output path; ``--resume``
  then finishes it, running only the missing chunks, and the output equals
  an uninterrupted run's bit for bit (every dataset and attribute).
* Without ``--resume`` an existing journal is refused in one line, and left
  as it is; ``--resume`` with other inputs or options is refused in one line
  naming what differs; ``--resume`` without a journal starts afresh, saying so.
* A write error injected into the journal mid-run fails with one line, and
  the journal it leaves lets ``--resume`` finish the run.
"""

from __future__ import annotations

import errno
import json
import os
import pathlib
import subprocess
import sys

import numpy as np
import pytest

import qmsr_oracle.oracle._surrogate as surrogate_run
import qmsr_oracle.execution.journal as _journal
from qmsr_oracle.execution.journal import Journal, JournalError, decode_result, encode_result
from qmsr_oracle.cli import main
from tests.cachegen import build_arrays, write_h5_cache
from tests.test_parallel import _untimed, assert_same_h5

ROOT = pathlib.Path(__file__).resolve().parent.parent

KILL_AFTER_FIRST_CHUNK = """
import os, signal, sys
from qmsr_oracle.execution import journal as _journal
from qmsr_oracle.oracle import _surrogate as _surrogate_run
if os.environ.get("TEST_SURROGATE_GROUP"):
    _surrogate_run.GROUP = int(os.environ["TEST_SURROGATE_GROUP"])
_put = _journal.Journal._put
def put(self, name, result, what):
    _put(self, name, result, what)
    if name.startswith("chunk-"):
        os.kill(os.getpid(), signal.SIGKILL)
_journal.Journal._put = put
from qmsr_oracle.cli import main
sys.exit(main(sys.argv[1:]))
"""


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    d = tmp_path_factory.mktemp("journal")
    arrays = build_arrays(np.random.default_rng(11), n_images=16, K=3, dim=16, samples_per_image=2, n_queries=6)
    return write_h5_cache(d / "c.h5", arrays)


def run(capsys, *argv):
    code = main([str(a) for a in argv])
    out = capsys.readouterr()
    return code, out.out, out.err


def killed_run(*argv, group=None):
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    if group is not None:
        env["TEST_SURROGATE_GROUP"] = str(group)
    return subprocess.run([sys.executable, "-c", KILL_AFTER_FIRST_CHUNK, *map(str, argv)], env=env,
                          capture_output=True, text=True, timeout=300)


def chunk_files(journal_dir):
    return sorted(p.name for p in pathlib.Path(journal_dir).glob("chunk-*.npz"))


COMMANDS = {
    "reduce": lambda c, o: ["reduce", "--cache", c, "--out", o, "--chunk-size", "2"],
    "solve-exact": lambda c, o: ["solve", "--cache", c, "--space", "unrestricted", "--split", "all", "--out", o,
                                 "--chunk-size", "3"],
    "solve-surrogate": lambda c, o: ["solve", "--cache", c, "--space", "single", "--solver", "surrogate",
                                     "--split", "all", "--out", o, "--chunk-size", "1"],
}


@pytest.mark.parametrize("what", sorted(COMMANDS))
def test_sigkill_then_resume_equals_uninterrupted(cache, tmp_path, capsys, what, monkeypatch):
    group = None
    if what == "solve-surrogate":
        # groups of 4: the 32 samples make 8 seeded groups, one chunk each, here and in the killed subprocess
        group = 4
        monkeypatch.setattr(surrogate_run, "GROUP", group)
    ref, out = tmp_path / "ref.h5", tmp_path / "out.h5"
    argv = COMMANDS[what](cache, out)
    code, _, err = run(capsys, *COMMANDS[what](cache, ref), "--quiet")
    assert code == 0, err
    proc = killed_run(*argv, "--quiet", group=group)
    assert proc.returncode == -9, proc.stderr  # SIGKILL
    jdir = tmp_path / "out.h5.journal"
    assert chunk_files(jdir) and len(chunk_files(jdir)) == 1
    assert not out.exists()  # a killed run leaves nothing at the output path

    # the resumed run computes only what is missing: spy on the tasks it runs
    ran = []
    import qmsr_oracle.execution._loky as _chunks  # the backend that runs a one-job map's tasks

    real = _chunks.run_pinned
    monkeypatch.setattr(_chunks, "run_pinned", lambda fn, task: ran.append(task) or real(fn, task))
    code, _, err = run(capsys, *argv, "--resume", "--quiet")
    assert code == 0, err
    assert "resuming from" in err and "1 of" in err
    assert_same_h5(ref, out)
    assert not jdir.exists()  # removed after success
    assert len(ran) >= 1
    # one chunk came from the journal: the run did one task fewer than the uninterrupted one would
    ran_all = []
    monkeypatch.setattr(_chunks, "run_pinned", lambda fn, task: ran_all.append(task) or real(fn, task))
    assert run(capsys, *COMMANDS[what](cache, tmp_path / "again.h5"), "--quiet")[0] == 0
    assert len(ran) == len(ran_all) - 1


def _reduce_tasks(monkeypatch):
    """The reduce chunks this process runs from now on (the cache has no statistics file beside it)."""
    import qmsr_oracle.execution._loky as _chunks  # the backend that runs a one-job map's tasks
    import qmsr_oracle.stats._reduce as _stats

    ran = []
    real = _chunks.run_pinned
    monkeypatch.setattr(_chunks, "run_pinned",
                        lambda fn, task: (ran.append(task) if fn is _stats._reduce_task else None) or real(fn, task))
    return ran


def test_analyze_removal_killed_then_resumed(cache, tmp_path, capsys, monkeypatch):
    ref, out = tmp_path / "ref", tmp_path / "out"
    argv = ["analyze", "removal", "--cache", cache, "--split", "all", "--chunk-size", "4"]
    assert not pathlib.Path(cache).with_suffix(".stats.h5").exists()  # the analysis reduces the cache itself
    reduced_all = _reduce_tasks(monkeypatch)
    assert run(capsys, *argv, "--out", ref, "--quiet")[0] == 0
    n_all = len(reduced_all)
    assert n_all >= 2  # 16 images in chunks of 4
    proc = killed_run(*argv, "--out", out, "--quiet")
    assert proc.returncode == -9, proc.stderr
    assert len(chunk_files(out / "removal.journal")) == 1  # the reduction's first chunk: its first step
    assert not (out / "removal.json").exists()
    reduced = _reduce_tasks(monkeypatch)
    code, _, err = run(capsys, *argv, "--out", out, "--quiet", "--resume")
    assert code == 0, err
    assert len(reduced) == n_all - 1  # the resumed run does not reduce what the journal holds
    a, b = (json.loads((d / "removal.json").read_text()) for d in (ref, out))
    assert _untimed(a) == _untimed(b)
    untimed_md = [[ln for ln in (d / "removal.md").read_text().splitlines()[3:] if not ln.endswith(" s")]
                  for d in (ref, out)]  # without the command line and the timing lines
    assert untimed_md[0] == untimed_md[1] and len(untimed_md[0]) > 10
    assert not (out / "removal.journal").exists()


ANALYSES = {
    # name: (argv without --out, the JSON it writes); shapley journals only when its work is fixed (orders or exact)
    "shapley": (["analyze", "shapley", "--split", "all", "--permutations", "3", "--seed", "1", "--chunk-size", "8"],
                "shapley.json"),
    "complementarity": (["analyze", "complementarity", "--split", "all", "--solver", "exact", "--chunk-size", "4"],
                        "complementarity.json"),
}


@pytest.mark.parametrize("name", sorted(ANALYSES))
def test_shapley_and_complementarity_killed_then_resumed(cache, tmp_path, capsys, name, monkeypatch):
    """SIGKILL after the first journalled chunk, then --resume: the same JSON as an uninterrupted run, less one task."""
    argv, out_json = ANALYSES[name]
    argv = [*argv, "--cache", cache]
    ref, out = tmp_path / "ref", tmp_path / "out"
    ran_all = []
    import qmsr_oracle.execution._loky as _chunks  # the backend that runs a one-job map's tasks

    real = _chunks.run_pinned
    monkeypatch.setattr(_chunks, "run_pinned", lambda fn, task: ran_all.append(task) or real(fn, task))
    code, _, err = run(capsys, *argv, "--out", ref, "--quiet")
    assert code == 0, err
    assert len(ran_all) >= 2  # more than one chunk, or a kill after the first would prove nothing
    proc = killed_run(*argv, "--out", out, "--quiet")
    assert proc.returncode == -9, proc.stderr
    jdir = out / f"{name}.journal"
    assert len(chunk_files(jdir)) == 1
    assert not (out / out_json).exists()  # nothing that looks complete
    ran = []
    monkeypatch.setattr(_chunks, "run_pinned", lambda fn, task: ran.append(task) or real(fn, task))
    code, _, err = run(capsys, *argv, "--out", out, "--quiet", "--resume")
    assert code == 0, err
    assert "resuming from" in err
    a, b = (json.loads((d / out_json).read_text()) for d in (ref, out))
    assert _untimed(a) == _untimed(b)
    if name == "shapley":  # --permutations fixes the method: no timed pilot may pick another one
        assert a["method"] == "permutation" and a["n_permutations"] == 3, (a["method"], a.get("choice"))
    assert len(ran) == len(ran_all) - 1
    assert not jdir.exists()


def test_existing_journal_refused_without_resume(cache, tmp_path, capsys):
    out = tmp_path / "s.h5"
    assert killed_run(*COMMANDS["reduce"](cache, out), "--quiet").returncode == -9
    before = chunk_files(tmp_path / "s.h5.journal")
    code, _, err = run(capsys, *COMMANDS["reduce"](cache, out), "--quiet")
    assert code == 2 and len(err.strip().splitlines()) == 1
    assert "--resume" in err and "s.h5.journal" in err
    assert chunk_files(tmp_path / "s.h5.journal") == before and not out.exists()


@pytest.mark.parametrize("change,word", [(["--chunk-size", "5"], "--chunk-size 2, this run has --chunk-size 5"),
                                         (["--split", "test"], "--split all, this run has --split test")])
def test_resume_with_other_options_refused(cache, tmp_path, capsys, change, word):
    out = tmp_path / "s.h5"
    argv = ["reduce", "--cache", cache, "--out", out]
    assert killed_run(*argv, "--chunk-size", "2", "--quiet").returncode == -9
    extra = change if change[0] == "--chunk-size" else change + ["--chunk-size", "2"]
    code, _, err = run(capsys, *argv, *extra, "--resume", "--quiet")
    assert code == 2 and len(err.strip().splitlines()) == 1
    assert "belongs to another run" in err and word in err
    assert len(chunk_files(tmp_path / "s.h5.journal")) == 1  # left as it was


def test_resume_with_another_cache_refused(cache, tmp_path, capsys):
    other = write_h5_cache(tmp_path / "other.h5", build_arrays(np.random.default_rng(12), n_images=16, K=3, dim=16,
                                                                samples_per_image=2, n_queries=6))
    out = tmp_path / "t.h5"
    assert killed_run(*COMMANDS["solve-exact"](cache, out), "--quiet").returncode == -9
    code, _, err = run(capsys, *COMMANDS["solve-exact"](other, out), "--resume", "--quiet")
    assert code == 2 and len(err.strip().splitlines()) == 1 and "input" in err


def test_resume_without_journal_starts_afresh(cache, tmp_path, capsys):
    ref, out = tmp_path / "ref.h5", tmp_path / "out.h5"
    assert run(capsys, *COMMANDS["reduce"](cache, ref), "--quiet")[0] == 0
    code, _, err = run(capsys, *COMMANDS["reduce"](cache, out), "--resume", "--quiet")
    assert code == 0 and "no journal" in err and "starting afresh" in err
    assert_same_h5(ref, out)


def test_resume_needs_out(cache, capsys):
    code, _, err = run(capsys, "solve", "--cache", cache, "--space", "single", "--resume")
    assert code == 2 and len(err.strip().splitlines()) == 1 and "--out" in err


@pytest.mark.parametrize("what", ["reduce", "solve-exact"])
def test_write_error_mid_run_is_one_line_and_journal_stays_usable(cache, tmp_path, capsys, monkeypatch, what):
    ref, out = tmp_path / "ref.h5", tmp_path / "out.h5"
    assert run(capsys, *COMMANDS[what](cache, ref), "--quiet")[0] == 0
    real = Journal._write_atomic
    calls = []

    def failing(path, data):
        calls.append(path.name)
        if path.name.startswith("chunk-") and len([c for c in calls if c.startswith("chunk-")]) == 3:
            raise OSError(errno.ENOSPC, "No space left on device")
        return real(path, data)

    monkeypatch.setattr(Journal, "_write_atomic", staticmethod(failing))
    code, _, err = run(capsys, *COMMANDS[what](cache, out), "--quiet")
    assert code == 2 and len(err.strip().splitlines()) == 1
    assert "No space left on device" in err and "--resume" in err and "chunk" in err
    assert not out.exists()
    jdir = tmp_path / "out.h5.journal"
    assert len(chunk_files(jdir)) == 2 and not list(jdir.glob(".*.tmp"))  # the failed chunk left no half file
    monkeypatch.setattr(Journal, "_write_atomic", staticmethod(real))
    code, _, err = run(capsys, *COMMANDS[what](cache, out), "--quiet", "--resume")
    assert code == 0, err
    assert_same_h5(ref, out)


def test_unreadable_chunk_is_recomputed(tmp_path):
    """A chunk file that cannot be read (damaged after the fact) is run again, not trusted."""
    j = Journal(tmp_path / "x.h5", resume=False).open({"n_tasks": 2})
    j.put(0, {"a": np.arange(3.0)})
    (j.path / "chunk-000000.npz").write_bytes(b"garbage")
    j.release()  # one writer per output: the first lets go
    j2 = Journal(tmp_path / "x.h5", resume=True).open({"n_tasks": 2})
    assert j2.get(0) is None and j2.get(1) is None


def test_encoding_round_trips_bits():
    r = {"w": np.array([0.1, -0.0, np.nan, 1e-300]), "b": np.array([True, False]), "none": None,
         "n": 3, "t": {"read": 0.1}, "empty": np.zeros((0, 3))}
    import io

    back = decode_result(io.BytesIO(encode_result(r)))
    assert back["w"].tobytes() == r["w"].tobytes() and back["b"].dtype == bool
    assert back["none"] is None and back["n"] == 3 and back["t"] == {"read": 0.1} and back["empty"].shape == (0, 3)
    with pytest.raises(TypeError):
        encode_result({"x": np.array([object()])})


def test_journal_refusals_are_journal_errors(tmp_path):
    Journal(tmp_path / "y.h5", resume=False).open({"n_tasks": 1, "k": 1}).release()
    with pytest.raises(JournalError):
        Journal(tmp_path / "y.h5", resume=False)
    with pytest.raises(JournalError, match="written with k 1, this run has k 2"):
        Journal(tmp_path / "y.h5", resume=True).open({"n_tasks": 1, "k": 2})
    assert _journal.journal_path(tmp_path / "y.h5").name == "y.h5.journal"
