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
                "chunk_size", "version", "writer_pid"):
        assert key in manifest, key
    assert isinstance(manifest["options"], dict) and manifest["spaces"] == ["single"]
    monkeypatch.setattr(cli_common, "__version__", "999.0")
    code, _, err = run(capsys, *solve_argv(cache, out, "--space", "single", "--resume"))
    assert code == 2 and f"qmsr-oracle version {manifest['version']}, this run has qmsr-oracle version 999.0" in err


# -- 2. one writer per output

HOLD_AFTER_FIRST_CHUNK = """
import os, sys, time
from qmsr_oracle.execution import journal as _journal
_put = _journal.Journal._put
def put(self, name, result, what):
    _put(self, name, result, what)
    if name.startswith("chunk-"):
        time.sleep(120)
_journal.Journal._put = put
from qmsr_oracle.cli import main
sys.exit(main(sys.argv[1:]))
"""


def held_run(*argv):
    """A writer that stops (alive, lock held) right after its first journalled chunk."""
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    return subprocess.Popen([sys.executable, "-c", HOLD_AFTER_FIRST_CHUNK, *map(str, argv)], env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)


def wait_for(cond, timeout=120.0):
    t0 = time.monotonic()
    while not cond():
        if time.monotonic() - t0 > timeout:
            raise AssertionError("timed out waiting")
        time.sleep(0.05)


def test_second_writer_is_refused_and_a_dead_writers_lock_taken_over(cache, tmp_path, capsys):
    out = tmp_path / "t.h5"
    argv = solve_argv(cache, out, "--space", "unrestricted")
    proc = held_run(*argv)
    try:
        wait_for(lambda: chunk_files(tmp_path / "t.h5.journal"))
        manifest = json.loads((tmp_path / "t.h5.journal" / "manifest.json").read_text())
        assert manifest["writer_pid"] == proc.pid
        for extra in ([], ["--resume"]):
            code, _, err = run(capsys, *argv, *extra)
            assert code == 2 and len(err.strip().splitlines()) == 1, err
            assert f"another qmsr-oracle (pid {proc.pid}) is writing {out}" in err, err
        assert chunk_files(tmp_path / "t.h5.journal") and not out.exists()
    finally:
        proc.kill()
        proc.wait()
    code, _, err = run(capsys, *argv, "--resume")
    assert code == 0, err
    assert f"took over the lock of {out} from pid {proc.pid} (no longer running)" in err
    assert out.exists() and not (tmp_path / "t.h5.journal").exists()
    assert not list(tmp_path.glob(".*.lock"))  # released and removed at the end


def test_library_journal_is_one_writer(tmp_path):
    from qmsr_oracle._util.lock import LockHeld
    from qmsr_oracle.execution.journal import Journal

    j = Journal(tmp_path / "x.h5", resume=False).open({"n_tasks": 2})
    with pytest.raises(LockHeld, match=f"pid {os.getpid()}"):
        Journal(tmp_path / "x.h5", resume=True)
    j.release()
    Journal(tmp_path / "x.h5", resume=True).open({"n_tasks": 2}).remove()
    assert not list(tmp_path.iterdir())


# -- 3. one generator of the default data

FIRST_RUN = """
import os, sys, time
import numpy as np
from qmsr_oracle import synth
from tests.cachegen import build_arrays, write_h5_cache
def generate(preset, *, seed, out, progress):
    with open(os.environ["TEST_MARKS"], "a") as fh:
        fh.write(f"{os.getpid()}\\n")
    arrays = build_arrays(np.random.default_rng(5), n_images=8, K=3, dim=8, samples_per_image=2, n_queries=4)
    tmp = str(out) + ".part.h5"
    write_h5_cache(tmp, arrays)
    time.sleep(float(os.environ.get("TEST_SLEEP", "0")))
    os.replace(tmp, out)
synth.generate = generate
from qmsr_oracle.datasets import default_cache
print(default_cache(progress=False))
"""


def test_two_first_runs_generate_the_default_data_once(tmp_path):
    home, marks = tmp_path / "home", tmp_path / "marks"
    env = dict(os.environ, PYTHONPATH=str(ROOT), QMSR_ORACLE_HOME=str(home), TEST_MARKS=str(marks))
    first = subprocess.Popen([sys.executable, "-c", FIRST_RUN], env=dict(env, TEST_SLEEP="4"),
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    wait_for(lambda: marks.exists())
    second = subprocess.run([sys.executable, "-c", FIRST_RUN], env=env, capture_output=True, text=True, timeout=300)
    out1, err1 = first.communicate(timeout=300)
    assert first.returncode == 0 and second.returncode == 0, (err1, second.stderr)
    assert marks.read_text().split() == [str(first.pid)]  # generated once, by the first
    assert out1 == second.stdout and pathlib.Path(out1.strip()).is_file()
    waits = [line for line in second.stderr.splitlines() if "waiting" in line]
    assert waits == [f"qmsr-oracle: waiting for another qmsr-oracle (pid {first.pid}) generating the built-in "
                     f"default data in {home}"], second.stderr
    assert "(once)" not in second.stderr and "stale" not in second.stderr


def test_an_error_never_names_an_option_not_given(tmp_path, capsys, monkeypatch):
    import qmsr_oracle.cli._common as common

    monkeypatch.setattr(common, "default_cache", lambda **kw: (_ for _ in ()).throw(
        ValueError("`--cache` /x/y.stats.h5 is stale: it changed")))
    code, _, err = run(capsys, "solve", "--space", "single", "--quiet")
    assert code == 2 and "--cache" not in err and "the built-in default data /x/y.stats.h5 is stale" in err


# -- 4. interruption says what it kept

def test_interruption_says_what_it_kept_and_drops_an_empty_journal(cache, tmp_path, capsys, monkeypatch):
    from qmsr_oracle.cli._common import EXIT_INTERRUPTED
    from qmsr_oracle.execution.journal import Journal

    out = tmp_path / "t.h5"
    argv = solve_argv(cache, out, "--space", "unrestricted")
    real = Journal._put

    def before_any(self, name, result, what):
        raise KeyboardInterrupt

    monkeypatch.setattr(Journal, "_put", before_any)
    code, _, err = run(capsys, *argv)
    assert code == EXIT_INTERRUPTED and err.strip() == "qmsr-oracle: interrupted", err
    assert not (tmp_path / "t.h5.journal").exists()  # no chunk: nothing to resume, the journal is gone

    def after_first(self, name, result, what):
        real(self, name, result, what)
        raise KeyboardInterrupt

    monkeypatch.setattr(Journal, "_put", after_first)
    code, _, err = run(capsys, *argv)  # not refused: the empty journal was removed
    total = json.loads((tmp_path / "t.h5.journal" / "manifest.json").read_text())["n_tasks"]
    assert total > 1
    assert code == EXIT_INTERRUPTED and err.strip() == (
        f"qmsr-oracle: interrupted; 1 of {total} chunks kept in {out}.journal: rerun the same command with --resume")
    monkeypatch.setattr(Journal, "_put", real)
    code, _, err = run(capsys, *argv, "--resume")
    assert code == 0 and f"(1 of {total} chunks done)" in err and out.exists()


# -- 5. one folder rule

def test_outputs_create_at_most_their_last_folder(cache, tmp_path, capsys):
    deep = tmp_path / "nope" / "dir"
    for argv in (["report", "baselines", "--cache", cache, "--out", deep, "--quiet"],
                 ["analyze", "removal", "--cache", cache, "--split", "all", "--out", deep, "--quiet"],
                 ["solve", "--cache", cache, "--space", "single,unrestricted", "--out", f"{deep}/", "--quiet"],
                 ["solve", "--cache", cache, "--space", "single", "--out", deep / "t.h5", "--quiet"]):
        code, _, err = run(capsys, *argv)
        assert code == 2 and len(err.strip().splitlines()) == 1, (argv, err)
        assert "does not exist" in err, err
        assert not (tmp_path / "nope").exists(), argv  # a typo builds no tree
    # the last missing component is created: `solve --space A,B --out DIR/`, like `report --out DIR`
    code, _, err = run(capsys, "solve", "--cache", cache, "--space", "single,unrestricted", "--split", "all",
                       "--out", f"{tmp_path / 'targets'}/", "--quiet")
    assert code == 0, err
    assert sorted(p.name for p in (tmp_path / "targets").iterdir()) == ["targets-single.h5", "targets-unrestricted.h5"]
    code, _, err = run(capsys, "report", "baselines", "--cache", cache, "--out", tmp_path / "rep", "--quiet")
    assert code == 0 and (tmp_path / "rep").is_dir(), err


# -- 6. replacing says so

def test_replacing_an_output_says_so(cache, tmp_path, capsys):
    out = tmp_path / "s.h5"
    argv = ["reduce", "--cache", cache, "--out", out, "--quiet"]
    code, _, err = run(capsys, *argv)
    assert code == 0 and "replaced" not in err
    before = out.read_bytes()
    code, _, err = run(capsys, *argv)
    assert code == 0 and [l for l in err.splitlines() if "replaced" in l] == [f"qmsr-oracle: replaced {out}"], err
    assert out.read_bytes() == before  # same inputs, the same bytes
    code, _, err = run(capsys, "solve", "--cache", cache, "--space", "single", "--out", tmp_path / "t.h5", "--quiet")
    assert code == 0 and "replaced" not in err
    code, _, err = run(capsys, "solve", "--cache", cache, "--space", "single", "--out", tmp_path / "t.h5", "--quiet")
    assert code == 0 and f"qmsr-oracle: replaced {tmp_path / 't.h5'}" in err.splitlines(), err


# -- 7. workers die with their parent

def _proc_status(pid):
    try:
        text = pathlib.Path(f"/proc/{pid}/status").read_text()
    except OSError:
        return None
    return dict(line.split(":\t", 1) for line in text.splitlines() if ":\t" in line)


def descendants(pid):
    """The live processes below ``pid`` (from /proc)."""
    children = {}
    for entry in pathlib.Path("/proc").iterdir():
        if entry.name.isdigit():
            st = _proc_status(entry.name)
            if st is not None:
                children.setdefault(int(st["PPid"].strip()), []).append(int(entry.name))
    out, todo = [], [pid]
    while todo:
        for child in children.get(todo.pop(), []):
            out.append(child)
            todo.append(child)
    return out


def alive(pid) -> bool:
    st = _proc_status(pid)
    return st is not None and not st["State"].startswith(("Z", "X"))  # a zombie is gone (only its entry stays)


@pytest.mark.skipif(not pathlib.Path("/proc/self/status").exists(), reason="needs /proc (Linux)")
@pytest.mark.parametrize("backend", ["loky", "dask"])
def test_sigkill_of_a_two_job_run_leaves_no_worker(cache, tmp_path, backend):
    if backend == "dask":
        pytest.importorskip("distributed")
    out = tmp_path / "t.h5"
    proc = held_run(*solve_argv(cache, out, "--space", "unrestricted", "--jobs", "2", "--chunk-size", "1",
                                "--backend", backend))
    try:
        wait_for(lambda: chunk_files(tmp_path / "t.h5.journal"))
        workers = [p for p in descendants(proc.pid) if alive(p)]
        assert len(workers) >= 2, workers  # the pool's processes (and helpers) are there
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    # a liveness bound, not a timing: the workers poll their parent every half second
    t0 = time.monotonic()
    while any(alive(p) for p in workers) and time.monotonic() - t0 < 30:
        time.sleep(0.1)
    left = [p for p in workers if alive(p)]
    for p in left:  # never leave them behind, even when the test fails
        os.kill(p, signal.SIGKILL)
    assert not left, f"{len(left)} of {len(workers)} worker processes outlived their killed parent"
