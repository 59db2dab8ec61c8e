"""Golden numbers: small fixed caches under ``tests/data/golden/`` with their exact statistics and targets.

``tests/test_golden.py`` recomputes them with the command line and compares
every array bit for bit. They change only when the numbers are meant to
change; then regenerate them, and say why in the commit message:

    python -m tests.golden regenerate      # rewrites tests/data/golden/*.npz (and the caches, if missing)

The caches themselves are committed (``cache-*.h5``, written once by
``tests.cachegen``), so a change of the test generator cannot move them.
"""

from __future__ import annotations

import pathlib
import sys
import tempfile

import h5py
import numpy as np

DATA = pathlib.Path(__file__).resolve().parent / "data" / "golden"

#: name -> (seed, build_arrays options); small enough to solve in a second, with 3 and 4 experts.
CACHES = {
    "k3": (101, {"n_images": 10, "K": 3, "dim": 8, "samples_per_image": 2, "n_queries": 5}),
    "k4": (202, {"n_images": 8, "K": 4, "dim": 12, "samples_per_image": 3, "n_queries": 6}),
}

#: The runs whose outputs are pinned: (label, command-line arguments after the cache).
RUNS = {
    "stats": ["reduce", "--split", "all"],
    "exact-single": ["solve", "--space", "single", "--split", "all"],
    "exact-unrestricted": ["solve", "--space", "unrestricted", "--split", "all"],
    "exact-uniform": ["solve", "--space", "uniform", "--split", "all"],
    "surrogate-single": ["solve", "--space", "single", "--solver", "surrogate", "--split", "all", "--seed", "3"],
}


#: Attributes that record the moment or the file, not the numbers (a checkout's mtime, durations).
VOLATILE = ("mtime", "seconds", "time", "path")


def torch_version() -> str:
    import torch

    return torch.__version__


def cache_path(name: str) -> pathlib.Path:
    return DATA / f"cache-{name}.h5"


def golden_path(name: str) -> pathlib.Path:
    return DATA / f"golden-{name}.npz"


def h5_numbers(path) -> dict:
    """Every dataset and every numeric attribute of an HDF5 file (names and paths of files left out)."""
    out = {}
    with h5py.File(path, "r") as f:
        def take(prefix, attrs):
            for k, v in attrs.items():
                v = np.asarray(v)
                if any(word in k for word in VOLATILE):
                    continue
                if v.dtype.kind in "biuf":
                    out[f"{prefix}@{k}"] = v

        take("", f.attrs)

        def visit(name, obj):
            if isinstance(obj, h5py.Dataset):
                value = obj[()]
                if isinstance(value, np.ndarray) and value.dtype.kind in "biufS":
                    out[name] = value
                elif np.isscalar(value) and np.asarray(value).dtype.kind in "biuf":
                    out[name] = np.asarray(value)
            take(name, obj.attrs)

        f.visititems(visit)
    return out


def compute(name: str, folder) -> dict:
    """The pinned numbers of cache ``name``, computed now by the command line (``label/key`` -> array)."""
    from qmsr_oracle.cli import main

    folder = pathlib.Path(folder)
    out = {}
    for label, argv in RUNS.items():
        target = folder / f"{name}-{label}.h5"
        code = main([argv[0], "--cache", str(cache_path(name)), *argv[1:], "--out", str(target), "--quiet"])
        if code != 0:
            raise RuntimeError(f"{label} on {name} failed (exit {code})")
        for key, value in h5_numbers(target).items():
            out[f"{label}/{key}"] = value
    return out


def regenerate() -> None:
    from tests.cachegen import build_arrays, write_h5_cache

    DATA.mkdir(parents=True, exist_ok=True)
    for name, (seed, options) in CACHES.items():
        if not cache_path(name).exists():
            write_h5_cache(cache_path(name), build_arrays(np.random.default_rng(seed), **options))
        with tempfile.TemporaryDirectory() as tmp:
            numbers = compute(name, tmp)
        numbers["torch_version"] = np.array(torch_version())  # the surrogate's bits hold for this torch only
        np.savez(golden_path(name), **{k.replace("/", "|"): v for k, v in numbers.items()})
        print(f"{golden_path(name)}: {len(numbers)} arrays")


def load(name: str) -> dict:
    with np.load(golden_path(name), allow_pickle=False) as z:
        return {k.replace("|", "/"): z[k] for k in z.files}


if __name__ == "__main__":
    if sys.argv[1:] != ["regenerate"]:
        sys.exit("usage: python -m tests.golden regenerate")
    regenerate()
