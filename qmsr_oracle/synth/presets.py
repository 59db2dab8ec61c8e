"""Named sizes of synthetic cache: the registry :data:`PRESETS`.

``PRESETS`` maps a name to a :class:`Preset` (feature dimension, dtype and
the planned samples of each (split, source) :class:`Cell`); the command
line's choices and the unknown-name error come from ``sorted(PRESETS)``.

Presets
-------
================  ====  ===============================  ======================
preset            D     samples (train / val / test)     size (float16)
================  ====  ===============================  ======================
``tiny``          32    16 / 8 / 12 (float32)            about 6 MB, for tests
``small``         1024  150 / 75 / 1,000                 0.63 GiB (the default)
``medium``        1024  8,000 / 1,500 / 1,500            about 6 GB
``paper-test``    1024  0 / 0 / 6,377                    3.4 GiB
``paper``         1024  39,390 / 6,835 / 6,377          about 30 GB
``stress``        256   0 / 0 / 600 (float32)            about 0.2 GB
``misrank``       256   1,200 / 300 / 300 (float32)      about 0.6 GB
================  ====  ===============================  ======================

``misrank`` (issue 19) is a world where Raw misranks most of the weighted
pairs: many look-alike masks (``distractor_mean`` 12 instead of 4, of the
query's own label with probability ``p_same_label`` 0.9 instead of 0.35,
``distractor_content`` 0.9-1.0 instead of 0.4-1.0) and a noisier raw
concept evidence (``zeta_sd`` 0.35 instead of 0.172); :data:`MISRANK_MODEL`.
On 180 test samples at D = 128 (seed 0) Raw's NDCG@10 is about 0.22 and its
top-1 IoU about 0.11, against 0.50 and 0.34 for the calibrated model, while
the exact single-expert oracle reaches about 0.49. It is the world on which
the router's rank loss and Raw fallback are tested (``docs/router.md``).

``stress`` is not calibrated to the paper: it is a harder world for the
oracles (``Preset.model`` overrides of the latent model, :data:`STRESS_MODEL`).
The experts sit far from Raw: each expert's own domain shift ``shift`` is
1.5 times the raw feature's norm instead of 0.07, so raw--enhanced cosines
drop from about 0.97 to about 0.5-0.6 and the fused feature's norm dips
between Raw and an expert (the score along a Raw--expert segment is no
longer monotone on about 38 % of the segments against 25 %: from Raw the
gradient can point away from a vertex that scores higher); relative to the
scores, the reachable intervals are about four times wider (the range of a
pair's segment scores is about 1.2 times the median raw score's magnitude,
against 0.3; ``tests/test_surrogate_stress.py`` checks these properties). The image and text means are orthogonal (``gap_cos`` 0 instead of
0.42) and the text's semantic part weaker (``b_text`` 0.3 instead of 0.55),
so about half the image--text cosines are negative, where the dip lowers a
score instead of raising it. The expert mean loses evidence
(``consensus_gain`` -0.05), so Uniform-9 is no longer a safe fallback. The
exact optimum stays well below 1 (about 0.82 against Raw 0.43), so the
preset tells a surrogate that follows the gradient from Raw apart from the
optimum; it is a test of robustness, not of the paper's numbers.
"""

from __future__ import annotations

import numbers
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from qmsr_oracle.synth.labels import HELD_OUT, SOURCE_LABELS, SOURCES, SPLITS

__all__ = ["SPLIT_MODES", "Cell", "Preset", "PRESETS", "STRESS_MODEL", "MISRANK_MODEL", "cells"]

SPLIT_MODES = ("random", "category-disjoint")


@dataclass(frozen=True)
class Cell:
    """Planned samples of one (split, source) cell of a preset.

    ``n_held_out`` of the ``n_samples`` samples have one of the eight
    :data:`HELD_OUT` labels; the category-disjoint split mode drops those of
    the train and val cells.
    """

    split: str
    source: str
    n_samples: int
    n_held_out: int

    def __post_init__(self):
        where = f"preset cell ({self.split}, {self.source})"
        if self.split not in SPLITS:
            raise ValueError(f"{where}: `split` must be one of {', '.join(SPLITS)}")
        if self.source not in SOURCES:
            raise ValueError(f"{where}: `source` must be one of {', '.join(SOURCES)}")
        for name in ("n_samples", "n_held_out"):
            value = getattr(self, name)
            if isinstance(value, (bool, np.bool_)) or not isinstance(value, numbers.Integral) or value < 0:
                raise ValueError(f"{where}: `{name}` must be a non-negative integer; found {value!r}")
        if self.n_held_out > self.n_samples:
            raise ValueError(f"{where}: `n_held_out` {self.n_held_out} exceeds `n_samples` {self.n_samples}")
        if self.n_held_out and not set(HELD_OUT) & set(SOURCE_LABELS[self.source]):
            raise ValueError(f"{where}: `n_held_out` must be 0, {self.source} has no held-out label")


@dataclass(frozen=True)
class Preset:
    """A named size of synthetic cache.

    Attributes
    ----------
    name : str
    dim : int
        Feature dimension D.
    dtype : {"float16", "float32"}
        Storage dtype of the features.
    cells : tuple of Cell
        Planned samples per (split, source), in generation order.
    description : str
    model : tuple of (str, float)
        Overrides of the latent model's parameters (fields of
        :class:`qmsr_oracle.synth.model._Model`); empty for the calibrated
        presets, so their output does not depend on this field.
    """

    name: str
    dim: int
    dtype: str
    cells: tuple[Cell, ...]
    description: str = ""
    model: tuple = ()

    def __post_init__(self):
        if isinstance(self.dim, (bool, np.bool_)) or not isinstance(self.dim, numbers.Integral) or self.dim < 2:
            raise ValueError(f"preset `{self.name}`: `dim` must be an integer >= 2; found {self.dim!r}")
        if self.dtype not in ("float16", "float32"):
            raise ValueError(f"preset `{self.name}`: `dtype` must be float16 or float32; found {self.dtype!r}")
        keys = [(c.split, c.source) for c in self.cells]
        if len(set(keys)) != len(keys):
            raise ValueError(f"preset `{self.name}`: a (split, source) cell appears twice in `cells`")
        from qmsr_oracle.synth.model import _Model
        known = set(_Model.__dataclass_fields__)
        for name, _ in self.model:
            if name not in known:
                raise ValueError(f"preset `{self.name}`: `model` overrides unknown parameter `{name}`")

    def latent_model(self, version: int | None = None):
        """The latent model of this preset: the calibrated one of generator `version`, with ``model`` applied.

        `version` None is the current :data:`~qmsr_oracle.synth.GENERATOR_VERSION`; a ``version``
        entry of ``model`` wins over it.
        """
        from dataclasses import replace
        from qmsr_oracle.synth.model import base_model
        base = base_model(version)
        return replace(base, **dict(self.model)) if self.model else base

    @property
    def n_samples(self) -> dict[str, dict[str, int]]:
        """Samples per split and source (split mode ``random``)."""
        return self.planned_counts("random")

    @property
    def n_held_out(self) -> dict[str, dict[str, int]]:
        """Samples with a held-out label, per split and source."""
        out: dict[str, dict[str, int]] = {}
        for c in self.cells:
            out.setdefault(c.split, {})[c.source] = c.n_held_out
        return out

    def planned_counts(self, split_mode: str = "random") -> dict[str, dict[str, int]]:
        """Samples written per split and source under `split_mode`.

        ``category-disjoint`` drops the held-out-label samples of train and
        val; the test split is the same in both modes.
        """
        _split_mode_iv(split_mode)
        out: dict[str, dict[str, int]] = {}
        for c in self.cells:
            drop = c.n_held_out if (split_mode == "category-disjoint" and c.split != "test") else 0
            out.setdefault(c.split, {})[c.source] = c.n_samples - drop
        return out

    def total(self, split: str | None = None, *, split_mode: str = "random") -> int:
        """Planned samples of `split` (all splits if None) under `split_mode`."""
        counts = self.planned_counts(split_mode)
        return sum(sum(v.values()) for s, v in counts.items() if split is None or s == split)


def cells(table: Mapping[str, Mapping[str, tuple[int, int]]]) -> tuple[Cell, ...]:
    """The cells of a preset from ``{split: {source: (n_samples, n_held_out)}}``, in the splits' and sources' order.

    Cells with no samples are left out; a split or source missing from
    ``table`` has none. A custom :class:`Preset` (a benchmark's or a test's
    world) is built from them.
    """
    return tuple(Cell(split, source, n, h) for split in SPLITS for source in SOURCES
                 for (n, h) in [table.get(split, {}).get(source, (0, 0))] if n > 0)


# The paper's counts (Sec. 4.1 and 4.3): test 1,382 COU + 3,115 UIIS10K +
# 1,880 USIS10K; train 39,390 and val 6,835 in all (our per-source choice
# below, TrashCan only in train/val like the public TrashCan splits); the
# held-out labels have 4,819 train, 1,067 val and 774 test samples, so the
# category-disjoint split keeps 34,571 train, 5,768 val, 5,603 seen test and
# 774 unseen test samples.
_PAPER_TEST = {"COU": (1382, 301), "UIIS10K": (3115, 321), "USIS10K": (1880, 152)}
_PAPER = {
    "train": {"COU": (9120, 1830), "TrashCan": (9870, 0), "UIIS10K": (12540, 2140),
              "USIS10K": (7860, 849)},
    "val": {"COU": (1310, 342), "TrashCan": (1905, 0), "UIIS10K": (2260, 468),
            "USIS10K": (1360, 257)},
    "test": _PAPER_TEST,
}

#: The latent-model overrides of the ``stress`` preset (module docstring: what and why).
STRESS_MODEL = (("shift", 1.5), ("shift_common", 0.2), ("gap_cos", 0.0), ("b_text", 0.3),
                ("consensus_gain", -0.05))

#: The latent-model overrides of the ``misrank`` preset (module docstring: Raw misranks most weighted pairs).
MISRANK_MODEL = (("distractor_mean", 12.0), ("p_same_label", 0.9), ("distractor_content", (0.9, 1.0)),
                 ("zeta_sd", 0.35))

PRESETS: dict[str, Preset] = {p.name: p for p in [
    Preset("tiny", 32, "float32", cells({
        "train": {"COU": (4, 1), "TrashCan": (4, 0), "UIIS10K": (4, 1), "USIS10K": (4, 0)},
        "val": {"COU": (2, 1), "TrashCan": (2, 0), "UIIS10K": (2, 0), "USIS10K": (2, 0)},
        "test": {"COU": (4, 1), "UIIS10K": (4, 1), "USIS10K": (4, 1)},
    }), "a few dozen samples in every split, D = 32, for tests (seconds)"),
    Preset("small", 1024, "float16", cells({
        "train": {"COU": (35, 7), "TrashCan": (37, 0), "UIIS10K": (48, 8), "USIS10K": (30, 3)},
        "val": {"COU": (15, 4), "TrashCan": (21, 0), "UIIS10K": (24, 5), "USIS10K": (15, 3)},
        "test": {"COU": (217, 47), "UIIS10K": (488, 50), "USIS10K": (295, 24)},
    }), "the built-in default data: 1,000 test, 150 train, 75 val samples, D = 1024 (about 0.65 GB)"),
    Preset("medium", 1024, "float16", cells({
        "train": {"COU": (1852, 372), "TrashCan": (2005, 0), "UIIS10K": (2547, 435),
                  "USIS10K": (1596, 172)},
        "val": {"COU": (287, 75), "TrashCan": (418, 0), "UIIS10K": (496, 103),
                "USIS10K": (299, 56)},
        "test": {"COU": (325, 71), "UIIS10K": (733, 75), "USIS10K": (442, 36)},
    }), "about 8,000 train, 1,500 val and 1,500 test samples, D = 1024"),
    Preset("paper-test", 1024, "float16", cells({"test": _PAPER_TEST}),
           "the paper's test split only: 6,377 samples, D = 1024 (about 3.6 GB)"),
    Preset("paper", 1024, "float16", cells(_PAPER),
           "the paper's train/val/test sizes 39,390 / 6,835 / 6,377, D = 1024 (about 30 GB)"),
    Preset("stress", 256, "float32", cells({
        "test": {"COU": (150, 30), "UIIS10K": (300, 30), "USIS10K": (150, 15)},
    }), "a hard world, not calibrated: experts far from Raw, wide score intervals, negative cosines; "
        "600 test samples, D = 256", model=STRESS_MODEL),
    Preset("misrank", 256, "float32", cells({
        "train": {"COU": (300, 0), "TrashCan": (300, 0), "UIIS10K": (300, 0), "USIS10K": (300, 0)},
        "val": {"COU": (75, 0), "TrashCan": (75, 0), "UIIS10K": (75, 0), "USIS10K": (75, 0)},
        "test": {"COU": (100, 0), "UIIS10K": (100, 0), "USIS10K": (100, 0)},
    }), "Raw misranks most weighted pairs (many look-alike masks, noisy raw evidence); not calibrated; "
        "1,200 train, 300 val, 300 test samples, D = 256", model=MISRANK_MODEL),
]}



def _preset_iv(preset) -> Preset:
    if isinstance(preset, Preset):
        return preset
    if not isinstance(preset, str):
        raise TypeError(f"`preset` must be a preset name or a Preset; found {type(preset).__name__}")
    if preset not in PRESETS:
        raise ValueError(f"`preset`: unknown preset `{preset}`; choose one of {', '.join(sorted(PRESETS))}")
    return PRESETS[preset]


def _split_mode_iv(split_mode) -> str:
    if split_mode not in SPLIT_MODES:
        raise ValueError(f"`split_mode` must be one of {', '.join(SPLIT_MODES)}; found {split_mode!r}")
    return split_mode

