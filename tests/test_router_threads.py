"""``train --seed N`` gives the same weights bit for bit with the command line's default thread count
(issue 19 §3): two fresh processes with the default environment (no OMP/MKL thread pinning)."""

from __future__ import annotations

import hashlib
import os
import subprocess
import sys

import pytest

from qmsr_oracle import synth
from qmsr_oracle.oracle import distillation_targets
from qmsr_oracle.synth.presets import cells
from qmsr_oracle.targets import write_targets

_CELLS = cells({
    "train": {"COU": (12, 0), "TrashCan": (12, 0), "UIIS10K": (12, 0), "USIS10K": (12, 0)},
    "val": {"COU": (3, 0), "TrashCan": (3, 0), "UIIS10K": (3, 0), "USIS10K": (3, 0)},
    "test": {"COU": (1, 0)},
})
PRESET = synth.Preset("router-threads", 256, "float32", _CELLS, "router thread-determinism test")
_THREAD_VARS = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS", "NUMBA_NUM_THREADS",
                "TORCH_NUM_THREADS")


def _train(tmp, name, cache, targets, threads=None):
    env = {k: v for k, v in os.environ.items() if k not in _THREAD_VARS}
    if threads is not None:
        env["OMP_NUM_THREADS"] = str(threads)
    out = tmp / name
    r = subprocess.run([sys.executable, "-m", "qmsr_oracle", "train", "--cache", str(cache), "--targets",
                        str(targets), "--out", str(out), "--epochs", "2", "--seed", "3", "--quiet"],
                       env=env, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    return hashlib.sha256((out / "router.safetensors").read_bytes()).hexdigest()


@pytest.mark.skipif((os.cpu_count() or 1) < 2, reason="needs two cores to run torch with more than one thread")
def test_train_same_seed_same_bytes_at_default_threads(tmp_path):
    cache = synth.generate(PRESET, seed=1, out=tmp_path / "cache.h5")
    targets = write_targets(distillation_targets(cache, space="single", split="train"), tmp_path / "t.h5")
    a = _train(tmp_path, "a", cache, targets)
    b = _train(tmp_path, "b", cache, targets)
    c = _train(tmp_path, "c", cache, targets, threads=1)
    assert a == b == c
