"""Every bad invocation of issue 8 section 1: exit 2, one stderr line, no traceback, nothing created.

Each case runs ``python -m qmsr_oracle.cli`` in a subprocess (as a user
would), in its own working folder with its own ``QMSR_ORACLE_HOME``; the
folders (and the shared inputs) are snapshotted before and after. The
subprocesses start in parallel (each pays ~2 s of torch import) and the
parametrised test checks each one's result.
"""

from __future__ import annotations

import concurrent.futures
import hashlib
import os
import pathlib
import re
import stat
import subprocess
import sys

import numpy as np
import pytest

from qmsr_oracle.stats import reduce_cache, write_stats
from qmsr_oracle.oracle import solve_space
from qmsr_oracle.spaces import parse_space
from qmsr_oracle.targets import targets_of_run, write_targets
from tests.cachegen import build_arrays, write_h5_cache

REPO = pathlib.Path(__file__).resolve().parents[1]
ROOT = os.geteuid() == 0 if hasattr(os, "geteuid") else False


def _torch_has_cuda() -> bool:
    import torch

    return torch.cuda.is_available()


def _sys_is_read_only() -> bool:
    try:
        fd = os.open("/sys/.qmsr-probe", os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    except OSError:
        return pathlib.Path("/sys").is_dir()
    os.close(fd)
    os.unlink("/sys/.qmsr-probe")
    return False


# (id, argv, expected substring of the one stderr line, setup)
# Placeholders: {cache} a valid cache with splits, {nosplit} one without `samples/split`,
# {stats} its statistics, {targets} a targets file of {cache}, {bad} a corrupt file,
# {work} the case's own (writable) folder, {ro} a read-only folder inside it.
CASES = [
    ("solve-out-is-folder", "solve --cache {cache} --space single --out {work}/folder", "{work}/folder is a folder"),
    ("reduce-out-is-folder", "reduce --cache {cache} --out {work}/folder", "{work}/folder is a folder"),
    ("synth-out-is-folder", "synth --preset tiny --out {work}/folder", "{work}/folder is a folder"),
    ("baselines-out-is-file", "report baselines --cache {cache} --out {work}/file.txt", "{work}/file.txt is a file"),
    ("coverage-out-is-file", "report coverage --cache {cache} --out {work}/file.txt", "{work}/file.txt is a file"),
    ("solve-out-readonly", "solve --cache {cache} --space single --out {ro}/t.h5", "{ro}/t.h5: cannot create files in {ro}"),
    ("coverage-out-readonly", "report coverage --cache {cache} --out {ro}/rr", "{ro}/rr: cannot create files"),
    ("solve-out-sys", "solve --cache {cache} --space single --out /sys/t.h5", "/sys/t.h5: cannot create files in /sys"),
    ("reduce-out-sys", "reduce --cache {cache} --out /sys/s.h5", "/sys/s.h5: cannot create files in /sys"),
    ("synth-out-sys", "synth --preset tiny --out /sys/c.h5", "/sys/c.h5: cannot create files in /sys"),
    ("baselines-out-sys", "report baselines --cache {cache} --out /sys/rr", "/sys/rr: cannot create files in /sys"),
    ("coverage-out-sys", "report coverage --cache {cache} --out /sys/rr", "/sys/rr: cannot create files in /sys"),
    ("solve-out-proc", "solve --cache {cache} --space single --out /proc/t.h5", "/proc/t.h5: cannot create files in /proc"),
    ("home-readonly", "solve --space single", "`QMSR_ORACLE_HOME` {ro}: cannot create files"),
    ("home-sys", "solve --space raw", "`QMSR_ORACLE_HOME` /sys"),
    ("home-under-sys", "report baselines --out {work}/rr", "`QMSR_ORACLE_HOME` /sys/qmsr-home"),
    ("device-cuda", "solve --cache {cache} --space single --solver surrogate --device cuda", "CUDA"),
    ("device-nonsense", "solve --cache {cache} --space single --solver surrogate --device gpu0", "`--device`: `gpu0` is not a torch device"),
    ("experts-empty", ["solve", "--cache", "{cache}", "--space", "single", "--experts", ""], "`--experts`: empty expert list"),
    ("experts-comma", "solve --cache {cache} --space unrestricted --experts ,", "`--experts`: empty expert list"),
    ("experts-with-fixed", "solve --cache {cache} --space fixed:E0 --experts E1", "`--experts` does not apply to `--space fixed:E0`"),
    ("experts-with-raw", "solve --cache {cache} --space raw --experts E1", "`--experts` does not apply to `--space raw`"),
    ("solvers-empty", ["report", "coverage", "--cache", "{cache}", "--out", "{work}/rr", "--solvers", ""], "`--solvers`: empty list"),
    ("solvers-comma", "report coverage --cache {cache} --out {work}/rr --solvers ,", "`--solvers`: empty list"),
    ("solvers-unknown", "report coverage --cache {cache} --out {work}/rr --solvers exact,best", "`--solvers`: unknown solver `best`"),
    ("solvers-on-baselines", "report baselines --cache {cache} --out {work}/rr --solvers exact", "`--solvers` applies to `report coverage` only"),
    ("verify-tol-negative", "verify --cache {cache} --targets {targets} --tol -1", "argument --tol: must be a finite number >= 0; found `-1`"),
    ("verify-tol-nan", "verify --cache {cache} --targets {targets} --tol nan", "argument --tol: must be a finite number >= 0; found `nan`"),
    ("verify-stats-as-cache", "verify --cache {stats} --targets {targets}", "is a statistics file"),
    ("split-empty-solve", "solve --cache {nosplit} --space single --split train", "split 'train' has no samples in {nosplit}"),
    ("split-empty-coverage", "report coverage --cache {nosplit} --split val --out {work}/rr", "split 'val' has no samples in {nosplit}"),
    ("jobs-zero-solve", "solve --cache {cache} --space single --jobs 0", "qmsr-oracle solve: error: argument --jobs"),
    ("jobs-zero-report", "report coverage --cache {cache} --jobs 0", "qmsr-oracle report coverage: error: argument --jobs"),
    ("seed-negative-solve", "solve --cache {cache} --space single --seed -1", "qmsr-oracle solve: error: argument --seed: the seed must be an integer >= 0"),
    ("seed-negative-synth", "synth --preset tiny --seed -5 --out {work}/c.h5", "qmsr-oracle synth: error: argument --seed: the seed must be an integer >= 0"),
    ("preset-unknown", "synth --preset huge --out {work}/c.h5", "argument --preset: invalid choice: 'huge'"),
    ("report-invalid-cache", "report coverage --cache {bad} --out {work}/rr", "{bad}"),
    ("solve-invalid-cache", "solve --cache {bad} --space single --out {work}/t.h5", "{bad}"),
    ("out-is-input", "reduce --cache {cache} --out {cache}", "is an input of this command"),
]

HOMES = {"home-readonly": "{ro}", "home-sys": "/sys", "home-under-sys": "/sys/qmsr-home"}


def _skip_reason(cid, argv):
    """Why a case cannot run on this machine (``None``: it runs)."""
    text = " ".join(argv) if isinstance(argv, list) else argv
    text += " " + HOMES.get(cid, "")
    if cid == "device-cuda" and _torch_has_cuda():
        return "torch sees a CUDA GPU here"
    if "/sys" in text and not _sys_is_read_only():
        return "/sys is writable here"
    if "{ro}" in text and ROOT:
        return "running as root: permission bits do not stop writes (the /sys cases cover it)"
    return None


def _snapshot(*roots) -> dict:
    """Every path under ``roots`` with its type, content hash and permission bits."""
    snap = {}
    for root in roots:
        root = pathlib.Path(root)
        if not root.exists():
            snap[str(root)] = None
            continue
        for p in [root, *sorted(root.rglob("*"))]:
            st = p.lstat()
            digest = hashlib.sha256(p.read_bytes()).hexdigest() if p.is_file() else ""
            snap[str(p)] = (stat.S_IFMT(st.st_mode), stat.S_IMODE(st.st_mode), digest)
    return snap


@pytest.fixture(scope="session")
def inputs(tmp_path_factory):
    """Shared read-only inputs: a cache, one without splits, its statistics and targets, a corrupt file."""
    d = tmp_path_factory.mktemp("cli-inputs")
    rng = np.random.default_rng(8)
    cache = write_h5_cache(d / "cache.h5", build_arrays(rng, n_images=4, K=3, dim=8))
    nosplit = write_h5_cache(d / "nosplit.h5", build_arrays(rng, n_images=3, K=3, dim=8, split=False))
    stats = reduce_cache(cache)
    write_stats(stats, d / "cache.stats.h5")
    run = solve_space(stats, parse_space("single", stats.experts), split="all")
    write_targets(targets_of_run(run, cache_path=cache), d / "targets.h5")
    (d / "bad.h5").write_bytes(b"\x89HDF\r\n\x1a\n" + b"\x00" * 64)
    return {"cache": str(cache), "nosplit": str(nosplit), "stats": str(d / "cache.stats.h5"),
            "targets": str(d / "targets.h5"), "bad": str(d / "bad.h5"), "dir": d}


def _env(home: str) -> dict:
    env = {k: v for k, v in os.environ.items() if not k.startswith(("QMSR_", "PYTHON"))}
    env.update(PYTHONPATH=str(REPO), QMSR_ORACLE_HOME=home, PYTHONDONTWRITEBYTECODE="1")
    return env


def _prepare(base: pathlib.Path, cid: str, argv, inputs) -> tuple[list, str, dict]:
    work = base / cid
    (work / "folder").mkdir(parents=True)
    (work / "file.txt").write_text("a user's file\n")
    ro = work / "ro"
    ro.mkdir()
    subs = {k: v for k, v in inputs.items() if k != "dir"}
    subs.update(work=str(work), ro=str(ro))
    argv = argv if isinstance(argv, list) else argv.split(" ")
    argv = [a.format(**subs) for a in argv]
    home = HOMES.get(cid, "{work}/home").format(**subs)
    ro.chmod(0o555)
    return argv, home, subs


@pytest.fixture(scope="session")
def results(tmp_path_factory, inputs):
    """Run every applicable case once, in parallel; ``{id: (rc, stdout, stderr, changed, subs)}``."""
    base = tmp_path_factory.mktemp("cli-cases")
    jobs = {}
    for cid, argv, _ in CASES:
        if _skip_reason(cid, argv):
            continue
        argv, home, subs = _prepare(base, cid, argv, inputs)
        roots = [base / cid, inputs["dir"]] + ([home] if not home.startswith("/sys") else [])
        jobs[cid] = (argv, home, subs, roots, _snapshot(*roots))

    def run(cid):
        argv, home, subs, roots, before = jobs[cid]
        proc = subprocess.run([sys.executable, "-m", "qmsr_oracle.cli", *argv], cwd=subs["work"], env=_env(home),
                              capture_output=True, text=True, timeout=120)
        return cid, (proc.returncode, proc.stdout, proc.stderr, _snapshot(*roots) != before, subs)

    with concurrent.futures.ThreadPoolExecutor(max_workers=min(4, os.cpu_count() or 1) + 1) as pool:
        out = dict(pool.map(run, jobs))
    for cid in jobs:
        (base / cid / "ro").chmod(0o755)
    assert not pathlib.Path("/sys/qmsr-home").exists()
    return out


@pytest.mark.parametrize("cid, argv, expected", CASES, ids=[c[0] for c in CASES])
def test_bad_invocation_is_one_line_exit_2_and_creates_nothing(results, cid, argv, expected):
    reason = _skip_reason(cid, argv)
    if reason:
        pytest.skip(reason)
    rc, out, err, changed, subs = results[cid]
    assert "Traceback" not in err, err
    assert rc == 2, (rc, err)
    assert err.count("\n") == 1 and err.endswith("\n"), err
    assert out == ""
    assert expected.format(**subs) in err, err
    assert ".tmp" not in err and ".qmsr-oracle-probe" not in err  # the user's path, never a temporary one
    assert not changed, "the command created or changed files"


def test_the_cases_cover_every_subcommand():
    commands = {(c[1] if isinstance(c[1], list) else c[1].split(" "))[0] for c in CASES}
    assert commands == {"solve", "reduce", "synth", "report", "verify"}


def _broken_pipe_run(argv, home):
    """Run with stdout a pipe whose read end is already closed (what `| head -1` leads to)."""
    r, w = os.pipe()
    os.close(r)
    try:
        proc = subprocess.run([sys.executable, "-m", "qmsr_oracle.cli", *argv], stdout=w, stderr=subprocess.PIPE,
                              env=_env(home), text=True, timeout=120)
    finally:
        os.close(w)
    return proc


def test_closed_stdout_exits_quietly_like_sigpipe(inputs, tmp_path):
    from qmsr_oracle.cli import EXIT_BROKEN_PIPE

    for argv in (["solve", "--cache", inputs["cache"], "--space", "single", "--split", "all", "--quiet"],
                 ["solve", "--cache", inputs["cache"], "--space", "raw", "--json", "--quiet"],
                 ["report", "baselines", "--cache", inputs["cache"], "--out", str(tmp_path / "rr"), "--quiet"],
                 ["solve", "--help"]):
        proc = _broken_pipe_run(argv, str(tmp_path / "home"))
        assert proc.returncode == EXIT_BROKEN_PIPE == 141, (argv, proc.stderr)
        assert "Traceback" not in proc.stderr and "BrokenPipe" not in proc.stderr and "Exception ignored" not in proc.stderr
    # the report that could not be printed was still written in full
    assert (tmp_path / "rr" / "baselines.md").read_text().startswith("# Baselines")


def test_progress_is_not_drawn_when_stderr_is_a_file(inputs, tmp_path):
    """stderr redirected: no `\\r` bars (the one-time messages only), stdout ends with the labelled time."""
    with open(tmp_path / "err.txt", "w") as err:
        proc = subprocess.run([sys.executable, "-m", "qmsr_oracle.cli", "reduce", "--cache", inputs["cache"],
                               "--out", str(tmp_path / "s.h5")], stderr=err, env=_env(str(tmp_path / "h")), timeout=120)
    assert proc.returncode == 0
    text = (tmp_path / "err.txt").read_text()
    assert "\r" not in text and len(text.splitlines()) == 1 and text.startswith("statistics of ")
    proc = subprocess.run([sys.executable, "-m", "qmsr_oracle.cli", "solve", "--cache", str(tmp_path / "s.h5"),
                           "--space", "unrestricted", "--split", "all"], capture_output=True, text=True,
                          env=_env(str(tmp_path / "h")), timeout=120)
    assert proc.returncode == 0 and proc.stderr == ""
    assert re.fullmatch(r"solved in \d+\.\d\d s", proc.stdout.splitlines()[-1])
