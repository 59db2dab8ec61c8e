"""Calibrated synthetic feature caches: the project's built-in default data.

No real feature cache ships with the toolkit (the paper's CLIP features of
COU, TrashCan, UIIS10K and USIS10K need the model hub), so this module
generates caches in the v1 format (``../shared/cache-format.md``) from a
latent model of underwater open-vocabulary retrieval, calibrated to the
paper's Table 1 (Raw, fixed experts, Uniform-9) and Table 4 (privileged
oracle action spaces) on the test split.

Generative model
----------------
*Labels.* 59 query labels (:data:`LABELS`) from the four source data sets,
each in one of 11 super-categories (:data:`SUPER_CATEGORIES`). A label ``l``
has a concept direction :math:`u_l` in :math:`\\mathbb{R}^D`, the sum of a
shared super-category direction and a label-specific one, so labels of one
super-category look alike.

*Images.* An image of source ``s`` holds 1 to 5 annotated objects of
distinct labels of ``s``; every (image, label present) pair is a sample, and
every label is one query (its text feature). The image has SAM-like
candidate masks, a clipped log-normal count (mean about 84, 15 to 200): per
object one or two near matches (IoU 0.7-0.95) and a few partial masks (parts
and supersets, IoU 0.1-0.6), tiny fragments (IoU below 0.05), look-alike
distractors (another, unannotated instance of the object's label, or an
object of the same super-category; IoU 0) and background masks (IoU 0).
Each candidate carries a content vector :math:`z^0_c` over the labels (how
much of each concept the mask shows).

*Degradation.* The image has a water type (a severity and a mixture of the
three degradation types of :data:`DEGRADATIONS`); each mask deviates from
it (log-normal factor per type), so degradation is spatially non-uniform.
A mask with total degradation :math:`d_c` shows its concepts attenuated to
:math:`(1 - d_c) z^0_c` under the raw image.

*Experts.* Expert ``e`` restores the fraction ``EFFICACY[e, t]`` of each
degradation type ``t`` of the mask, keeps the fraction ``1 - DISTORTION[e, g]``
of the cues of super-category ``g`` and ``1 - COST[e]`` of every cue (its
domain shift): it multiplies the clean content by
:math:`m_{ce,l} = (1 - d_c + r_{ce})(1 - \\mathrm{DISTORTION}_{e,g(l)})(1 -
\\mathrm{COST}_e)`, :math:`r_{ce} = \\sum_t \\mathrm{EFFICACY}_{e,t}\\,\\delta_{c,t}`.
Experts are modelled as a consensus plus zero-sum deviations: the evidence
of label ``l`` in mask ``c`` under expert ``e`` is

.. math::

    z^{E}_{ce,l} = (1 + \\gamma_0)\\,(1 - d_c)\\,z^0_{c,l}\\,
        \\frac{m_{ce,l}}{\\tfrac1K \\sum_{e'} m_{ce',l}}
        + \\zeta_{c,l} + \\varepsilon_{ce,l} + \\eta_{e,l},
    \\qquad z^R_{c,l} = (1 - d_c)\\,z^0_{c,l} + \\zeta_{c,l},

with :math:`\\zeta_c` the mask's own confusion noise (shared by Raw and the
experts), :math:`\\varepsilon_{ce}` the expert's error on the mask and
:math:`\\eta_e` its change of the whole image (shared by the image's masks),
both Gaussian with scales ``NOISE[e]`` and conditioned on summing to zero
over the experts (:func:`_zero_sum`). So the expert mean (the Uniform-9 mix)
carries Raw's evidence times :math:`1 + \\gamma_0` (paper Table 1: Uniform-9
is 0.24 % above Raw), SLURPP (a low-noise generalist whose domain shift costs
more than its restoration gains) sits 1-2 % below Raw, the specialists'
larger errors put them further below, and the oracle can exploit, per mask,
which expert restores its degradation type, which distorts the query's
category least and whose error points the right way (paper Table 4). Only
the labels present in an image (its objects' and its masks' content) carry
evidence.

*Features (modality gap).* With orthonormal base directions (an image mean
:math:`m_I`, a text mean :math:`m_T` at cosine ``gap_cos`` to it, 11
super-category and 59 label directions, :math:`u_l` mixing its label's and
its super-category's), degradation signatures :math:`w_t`, a shift
:math:`s_0` shared by the experts and one :math:`s_e` per expert (all
orthogonal to the semantic span),

.. math::

    R_c &= a_I m_I + \\textstyle\\sum_l z^R_{c,l} u_l
          + \\kappa \\sum_t \\delta_{c,t} w_t + n_c, \\\\
    E_{ce} &= a_I m_I + \\textstyle\\sum_l z^E_{ce,l} u_l
          + \\kappa \\sum_t (1 - \\mathrm{EFFICACY}_{e,t})\\,\\delta_{c,t} w_t + n_c
          + \\lVert R_c \\rVert (B_{ce} + s_0 + s_e), \\\\
    T_l &= a_T m_T + b_T u_l + \\xi_l,

with isotropic noise :math:`n_c` (the mask's nuisance, shared), :math:`B_{ce}`
(zero-sum over experts) and :math:`\\xi_l`. This gives raw--enhanced cosines
of 0.95-0.99 (median 0.966; SLURPP, the low-noise one, is the closest to Raw),
image--text cosines in the CLIP range (5 % to 95 %: about 0.13 to 0.34)
and lets a router see each mask's degradation in its raw feature.

The retrieval score of a fused feature is :math:`\\cos(F_c, T)` (paper
Eq. 7-10). The module's parameters were calibrated with
``benchmarks/calibration.py``: on the test split, Raw NDCG@10 about 0.465,
the best fixed expert (SLURPP) 1-2 % below it, Uniform-9 within 0.5 %, the
exact unrestricted oracle about 0.83 and the single-expert space about 99 %
of its gain.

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
================  ====  ===============================  ======================

The test split of ``paper`` (and ``paper-test``) has the paper's 1,382 COU,
3,115 UIIS10K and 1,880 USIS10K samples. Our per-source choice for train /
val (the paper gives only the totals): COU 9,120 / 1,310, TrashCan 9,870 /
1,905 (TrashCan only in train and val, like its public splits), UIIS10K
12,540 / 2,260, USIS10K 7,860 / 1,360. The held-out labels have 4,819
train (COU 1,830, UIIS10K 2,140, USIS10K 849), 1,067 val (342, 468, 257)
and 774 test (301, 321, 152) samples, so ``split_mode="category-disjoint"``
keeps the paper's 34,571 train, 5,768 val, 5,603 seen test and 774 unseen
test samples. ``small`` has 1,000 test samples (not the minimum 300) because
the calibration contracts are tight: with 1,000 samples the standard error
of Raw NDCG@10 is about 0.009 and that of the paired differences to SLURPP
and Uniform-9 about 0.4 % and 0.2 % of Raw.

Determinism and streaming
-------------------------
Every random draw comes from a numpy ``Generator`` seeded by a child of
``SeedSequence(seed)`` with a fixed spawn key: ``(0, split, source)`` for the
plan of a (split, source) cell (how many objects each image has, which
labels), ``(1, split, source, j)`` for image ``j`` of that cell and ``(2,)``
for the world (directions of labels, experts and text). So the output does
not depend on how the stream is chunked, a cell's images do not depend on
the other cells (the ``paper-test`` preset is exactly the test split of
``paper``), and memory is bounded by one chunk of images.

Examples
--------
>>> from qmsr_oracle.synth import PRESETS, iter_synth_chunks
>>> preset = PRESETS["tiny"]
>>> preset.n_samples["test"]
{'COU': 4, 'UIIS10K': 4, 'USIS10K': 4}
>>> chunk = next(iter_synth_chunks("tiny", seed=0, splits=("test",)))
>>> chunk.raw.shape[1], chunk.experts.shape[1:], len(chunk.queries.labels)
(32, (9, 32), 59)
"""

from __future__ import annotations

import numbers
import pathlib
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field

import numpy as np

__all__ = [
    "COST",
    "DEGRADATIONS",
    "DISTORTION",
    "EFFICACY",
    "EXPERTS",
    "GENERATOR_VERSION",
    "HELD_OUT",
    "LABELS",
    "LABEL_MERGES",
    "NOISE",
    "PRESETS",
    "SOURCES",
    "SOURCE_LABELS",
    "SPLITS",
    "SPLIT_MODES",
    "SUPER_CATEGORIES",
    "Cell",
    "Preset",
    "SynthChunk",
    "SynthQueries",
    "generate",
    "count_images",
    "iter_synth_chunks",
    "synth_queries",
    "synth_stats",
]

#: Bumped whenever the generated bytes change for a given (preset, seed).
GENERATOR_VERSION = 1

EXPERTS = ("FUnIE-GAN", "U-Shape Transformer", "UColor", "Semi-UIR", "PUGAN", "WF-Diff",
           "WaterMamba", "SS-UIE", "SLURPP")
SOURCES = ("COU", "TrashCan", "UIIS10K", "USIS10K")
SPLITS = ("train", "val", "test")
SPLIT_MODES = ("random", "category-disjoint")
DEGRADATIONS = ("color cast", "haze", "low light")
SUPER_CATEGORIES = ("fish", "invertebrate", "seabed", "plant", "diver", "robot", "structure",
                    "container", "utensil", "rod", "soft debris")

# (label, super-category, sources, relative frequency within a source).
# COU: its 24 man-made object classes; TrashCan: the 22 classes of
# TrashCan-Instance; UIIS10K: 10 classes; USIS10K: 7 classes. 63 names, 59
# labels after merging (see LABEL_MERGES).
_LABEL_TABLE = (
    # COU
    ("Scissors", "utensil", ("COU",), 1.0),
    ("Plastic Cup", "container", ("COU",), 1.2),
    ("Metal Rod", "rod", ("COU",), 0.8),
    ("Fork", "utensil", ("COU",), 0.9),
    ("Bottle", "container", ("COU",), 1.5),
    ("Soda Can", "container", ("COU",), 1.1),
    ("Case", "container", ("COU",), 0.6),
    ("Plastic Bag", "soft debris", ("COU",), 1.2),
    ("Cup", "container", ("COU",), 0.9),
    ("Goggles", "diver", ("COU",), 0.8),
    ("Flipper", "diver", ("COU",), 0.8),
    ("LoCo", "robot", ("COU",), 0.7),
    ("Aqua", "robot", ("COU",), 0.7),
    ("Pipe", "rod", ("COU",), 1.0),
    ("Snorkel", "diver", ("COU",), 0.7),
    ("Spoon", "utensil", ("COU",), 0.9),
    ("Lure", "utensil", ("COU",), 0.8),
    ("Screwdriver", "utensil", ("COU",), 0.8),
    ("Car", "structure", ("COU",), 0.5),
    ("Tripod", "structure", ("COU",), 0.6),
    ("ROV", "robot", ("COU",), 0.9),
    ("Knife", "utensil", ("COU",), 0.8),
    ("Dive Weight", "diver", ("COU",), 0.7),
    ("Glove", "diver", ("COU",), 0.6),
    # TrashCan-Instance
    ("rov", "robot", ("TrashCan",), 1.6),
    ("plant", "plant", ("TrashCan",), 1.0),
    ("animal_fish", "fish", ("TrashCan",), 1.4),
    ("animal_starfish", "invertebrate", ("TrashCan",), 0.9),
    ("animal_shells", "invertebrate", ("TrashCan",), 0.8),
    ("animal_crab", "invertebrate", ("TrashCan",), 0.9),
    ("animal_eel", "fish", ("TrashCan",), 0.7),
    ("animal_etc", "invertebrate", ("TrashCan",), 0.8),
    ("trash_clothing", "soft debris", ("TrashCan",), 0.6),
    ("trash_pipe", "rod", ("TrashCan",), 0.8),
    ("trash_bottle", "container", ("TrashCan",), 1.0),
    ("trash_bag", "soft debris", ("TrashCan",), 1.2),
    ("trash_snack_wrapper", "soft debris", ("TrashCan",), 0.8),
    ("trash_can", "container", ("TrashCan",), 1.0),
    ("trash_cup", "container", ("TrashCan",), 0.8),
    ("trash_container", "container", ("TrashCan",), 0.9),
    ("trash_unknown_instance", "soft debris", ("TrashCan",), 1.3),
    ("trash_branch", "plant", ("TrashCan",), 0.7),
    ("trash_wreckage", "structure", ("TrashCan",), 0.7),
    ("trash_tarp", "soft debris", ("TrashCan",), 0.6),
    ("trash_rope", "rod", ("TrashCan",), 0.9),
    ("trash_net", "soft debris", ("TrashCan",), 0.8),
    # UIIS10K (fish, ruins, human and robots are shared with USIS10K)
    ("fish", "fish", ("UIIS10K", "USIS10K"), 2.5),
    ("reptiles", "fish", ("UIIS10K",), 0.8),
    ("arthropoda", "invertebrate", ("UIIS10K",), 1.0),
    ("corals", "seabed", ("UIIS10K",), 1.4),
    ("mollusk", "invertebrate", ("UIIS10K",), 0.9),
    ("plants", "plant", ("UIIS10K",), 1.0),
    ("ruins", "structure", ("UIIS10K", "USIS10K"), 1.0),
    ("garbage", "soft debris", ("UIIS10K",), 0.9),
    ("human", "diver", ("UIIS10K", "USIS10K"), 1.3),
    ("robots", "robot", ("UIIS10K", "USIS10K"), 0.9),
    # USIS10K only
    ("reefs", "seabed", ("USIS10K",), 1.5),
    ("aquatic plants", "plant", ("USIS10K",), 1.0),
    ("sea-floor", "seabed", ("USIS10K",), 1.2),
)

#: Duplicate class names merged into one label (name in a source -> label).
#: Same concept, same query: UIIS10K's and USIS10K's ``fish`` and ``robots``;
#: USIS10K's ``wrecks/ruins`` is UIIS10K's ``ruins`` and its ``human
#: divers`` is UIIS10K's ``human``. Different spellings in different sources
#: that name different annotation protocols (COU ``ROV`` vs TrashCan ``rov``,
#: ``plants``/``aquatic plants``/``plant``) stay separate labels.
LABEL_MERGES = {
    ("UIIS10K", "fish"): "fish", ("USIS10K", "fish"): "fish",
    ("UIIS10K", "robots"): "robots", ("USIS10K", "robots"): "robots",
    ("UIIS10K", "ruins"): "ruins", ("USIS10K", "wrecks/ruins"): "ruins",
    ("UIIS10K", "human"): "human", ("USIS10K", "human divers"): "human",
}

LABELS: tuple[str, ...] = tuple(row[0] for row in _LABEL_TABLE)
HELD_OUT = ("arthropoda", "Lure", "Plastic Cup", "robots", "ruins", "Scissors", "Soda Can", "Spoon")
SOURCE_LABELS: dict[str, tuple[str, ...]] = {
    s: tuple(row[0] for row in _LABEL_TABLE if s in row[2]) for s in SOURCES}

_LABEL_INDEX = {name: i for i, name in enumerate(LABELS)}
_LABEL_GROUP = np.array([SUPER_CATEGORIES.index(row[1]) for row in _LABEL_TABLE], dtype=np.int64)
_LABEL_WEIGHT = np.array([row[3] for row in _LABEL_TABLE], dtype=np.float64)
_HELD_OUT_MASK = np.isin(np.array(LABELS), HELD_OUT)
_STUFF_GROUPS = (SUPER_CATEGORIES.index("seabed"), SUPER_CATEGORIES.index("plant"))


def _frozen(a) -> np.ndarray:
    a = np.array(a, dtype=np.float64)
    a.flags.writeable = False
    return a


#: Fraction of each degradation type (columns: DEGRADATIONS) of a mask that
#: each expert (rows: EXPERTS) restores. The type specialists restore their
#: types well; SLURPP is a generalist close to the expert mean.
EFFICACY = _frozen([
    # cast  haze  light
    [0.55, 0.15, 0.45],   # FUnIE-GAN
    [0.65, 0.45, 0.10],   # U-Shape Transformer
    [0.85, 0.20, 0.15],   # UColor
    [0.35, 0.60, 0.40],   # Semi-UIR
    [0.70, 0.25, 0.30],   # PUGAN
    [0.20, 0.75, 0.45],   # WF-Diff
    [0.45, 0.55, 0.20],   # WaterMamba
    [0.30, 0.35, 0.75],   # SS-UIE
    [0.50, 0.42, 0.36],   # SLURPP
])

#: Fraction of the cues of each super-category (columns: SUPER_CATEGORIES)
#: that each expert (rows: EXPERTS) distorts (colour shifts that change what
#: a fish, a coral or a plastic cup looks like). SLURPP distorts little and
#: evenly.
DISTORTION = _frozen([
    # fish inv  sea  plnt divr robt strc cont uten rod  soft
    [0.30, 0.25, 0.05, 0.05, 0.05, 0.10, 0.05, 0.30, 0.25, 0.05, 0.10],  # FUnIE-GAN
    [0.15, 0.10, 0.30, 0.25, 0.05, 0.05, 0.20, 0.05, 0.10, 0.25, 0.05],  # U-Shape Transformer
    [0.10, 0.05, 0.30, 0.30, 0.20, 0.05, 0.05, 0.05, 0.05, 0.10, 0.25],  # UColor
    [0.05, 0.30, 0.20, 0.10, 0.25, 0.30, 0.05, 0.10, 0.05, 0.05, 0.10],  # Semi-UIR
    [0.30, 0.05, 0.05, 0.05, 0.10, 0.10, 0.30, 0.25, 0.10, 0.05, 0.05],  # PUGAN
    [0.05, 0.10, 0.20, 0.05, 0.30, 0.25, 0.05, 0.05, 0.30, 0.25, 0.05],  # WF-Diff
    [0.10, 0.05, 0.05, 0.25, 0.20, 0.10, 0.25, 0.30, 0.05, 0.10, 0.30],  # WaterMamba
    [0.18, 0.20, 0.10, 0.05, 0.10, 0.25, 0.10, 0.05, 0.30, 0.30, 0.20],  # SS-UIE
    [0.12, 0.12, 0.12, 0.12, 0.12, 0.12, 0.12, 0.12, 0.12, 0.12, 0.12],  # SLURPP
])

#: Fraction of every cue lost to each expert's domain shift (SLURPP's
#: generative restoration drifts furthest from the raw-image statistics).
COST = _frozen([0.04, 0.04, 0.04, 0.04, 0.04, 0.04, 0.04, 0.04, 0.095])

#: Relative size of each expert's own error (GAN artefacts are the largest).
NOISE = _frozen([1.8, 1.5, 1.6, 1.6, 1.7, 1.6, 1.5, 1.6, 0.3])


@dataclass(frozen=True)
class _Model:
    """Scalar parameters of the latent model (see the module docstring)."""

    # candidate masks per image: round(lognormal(log_mean, log_sd)) clipped
    cand_log_mean: float = 4.32
    cand_log_sd: float = 0.5
    cand_min: int = 15
    cand_max: int = 200
    # objects per image (probabilities of 1..5 objects)
    objects_p: tuple = (0.15, 0.2, 0.3, 0.2, 0.15)
    # masks per object
    p_two_near: float = 0.35
    part_mean: float = 3.0
    p_superset: float = 0.4
    distractor_mean: float = 4.0
    p_same_label: float = 0.35
    p_fragment: float = 0.12
    p_stuff: float = 0.5
    # content strengths (fractions of an object's visibility)
    visibility: tuple = (0.45, 1.0)
    near_content: tuple = (0.85, 1.0)
    part_content: tuple = (0.5, 0.95)
    fragment_content: tuple = (0.1, 0.5)
    distractor_content: tuple = (0.4, 1.0)
    stuff_content: tuple = (0.1, 0.45)
    # degradation
    severity_beta: tuple = (2.0, 2.5)
    type_dirichlet: float = 0.8
    mask_log_sd: float = 0.45
    max_degradation: float = 0.85
    # concept-evidence noise (labels present in the image)
    zeta_sd: float = 0.172         # raw confusion of a mask
    eps_sd: float = 0.05           # an expert's error on a mask (times NOISE[e]), zero-sum over experts
    eta_sd: float = 0.03           # an expert's change of a whole image, zero-sum over experts
    consensus_gain: float = 0.003  # relative evidence gain of the expert mean over Raw
    # global scales of the expert tables
    restore_scale: float = 1.0
    distort_scale: float = 1.0
    cost_scale: float = 1.0
    # D-space geometry (per-coordinate standard deviations)
    a_image: float = 1.0
    a_text: float = 1.0
    b_text: float = 0.55
    gap_cos: float = 0.42
    super_share: float = 0.35      # squared cosine of a label direction with its super-category's
    nuisance_sd: float = 1.0 / 32  # n_c per coordinate
    expert_sd: float = 0.1 / 32    # B_ce per coordinate (relative to |R_c|), zero-sum over experts
    shift: float = 0.07            # norm of each expert's own domain shift (relative to |R_c|)
    shift_common: float = 0.15     # norm of the domain shift shared by the experts (relative)
    cast: float = 0.3              # norm of the degradation signature per unit of degradation
    text_sd: float = 0.4 / 32      # xi_l per coordinate


_MODEL = _Model()


# ----------------------------------------------------------------------------
# presets
# ----------------------------------------------------------------------------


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
                raise ValueError(f"{where}: `{name}` must be a non-negative integer, got {value!r}")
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
    """

    name: str
    dim: int
    dtype: str
    cells: tuple[Cell, ...]
    description: str = ""

    def __post_init__(self):
        if isinstance(self.dim, (bool, np.bool_)) or not isinstance(self.dim, numbers.Integral) or self.dim < 2:
            raise ValueError(f"preset `{self.name}`: `dim` must be an integer >= 2, got {self.dim!r}")
        if self.dtype not in ("float16", "float32"):
            raise ValueError(f"preset `{self.name}`: `dtype` must be float16 or float32, got {self.dtype!r}")
        keys = [(c.split, c.source) for c in self.cells]
        if len(set(keys)) != len(keys):
            raise ValueError(f"preset `{self.name}`: a (split, source) cell appears twice in `cells`")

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


def _cells(table: Mapping[str, Mapping[str, tuple[int, int]]]) -> tuple[Cell, ...]:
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

PRESETS: dict[str, Preset] = {p.name: p for p in [
    Preset("tiny", 32, "float32", _cells({
        "train": {"COU": (4, 1), "TrashCan": (4, 0), "UIIS10K": (4, 1), "USIS10K": (4, 0)},
        "val": {"COU": (2, 1), "TrashCan": (2, 0), "UIIS10K": (2, 0), "USIS10K": (2, 0)},
        "test": {"COU": (4, 1), "UIIS10K": (4, 1), "USIS10K": (4, 1)},
    }), "a few dozen samples in every split, D = 32, for tests (seconds)"),
    Preset("small", 1024, "float16", _cells({
        "train": {"COU": (35, 7), "TrashCan": (37, 0), "UIIS10K": (48, 8), "USIS10K": (30, 3)},
        "val": {"COU": (15, 4), "TrashCan": (21, 0), "UIIS10K": (24, 5), "USIS10K": (15, 3)},
        "test": {"COU": (217, 47), "UIIS10K": (488, 50), "USIS10K": (295, 24)},
    }), "the built-in default data: 1,000 test, 150 train, 75 val samples, D = 1024 (about 0.65 GB)"),
    Preset("medium", 1024, "float16", _cells({
        "train": {"COU": (1852, 372), "TrashCan": (2005, 0), "UIIS10K": (2547, 435),
                  "USIS10K": (1596, 172)},
        "val": {"COU": (287, 75), "TrashCan": (418, 0), "UIIS10K": (496, 103),
                "USIS10K": (299, 56)},
        "test": {"COU": (325, 71), "UIIS10K": (733, 75), "USIS10K": (442, 36)},
    }), "about 8,000 train, 1,500 val and 1,500 test samples, D = 1024"),
    Preset("paper-test", 1024, "float16", _cells({"test": _PAPER_TEST}),
           "the paper's test split only: 6,377 samples, D = 1024 (about 3.6 GB)"),
    Preset("paper", 1024, "float16", _cells(_PAPER),
           "the paper's train/val/test sizes 39,390 / 6,835 / 6,377, D = 1024 (about 30 GB)"),
]}


# ----------------------------------------------------------------------------
# plan: objects and labels of every image (cheap, computed up front)
# ----------------------------------------------------------------------------


@dataclass(frozen=True)
class _CellPlan:
    split_index: int
    source_index: int
    labels: list          # per image: int64 array of its objects' label indices


def _seed_rng(seed: int, *key: int) -> np.random.Generator:
    return np.random.Generator(np.random.PCG64(np.random.SeedSequence(seed, spawn_key=key)))


def _distinct_labels(rng, candidates: np.ndarray, counts: np.ndarray) -> list:
    """For each row, `counts[i]` distinct labels of `candidates`, weighted (Gumbel top-k)."""
    if candidates.size == 0:
        return [np.zeros(0, np.int64) for _ in counts]
    keys = np.log(_LABEL_WEIGHT[candidates])[None, :] + rng.gumbel(size=(len(counts), candidates.size))
    order = np.argsort(-keys, axis=1, kind="stable")
    return [candidates[order[i, :counts[i]]] for i in range(len(counts))]


def _plan_cell(cell: Cell, seed: int, model: _Model) -> _CellPlan:
    si, ci = SPLITS.index(cell.split), SOURCES.index(cell.source)
    if cell.n_samples == 0:
        return _CellPlan(si, ci, [])
    rng = _seed_rng(seed, 0, si, ci)
    src = np.array([_LABEL_INDEX[n] for n in SOURCE_LABELS[cell.source]], dtype=np.int64)
    held, seen = src[_HELD_OUT_MASK[src]], src[~_HELD_OUT_MASK[src]]
    p = np.asarray(model.objects_p, dtype=np.float64)
    k_max = min(len(p), src.size)
    p = p[:k_max] / p[:k_max].sum()
    draws = rng.choice(np.arange(1, k_max + 1), size=cell.n_samples, p=p)
    total = np.cumsum(draws)
    n_img = int(np.searchsorted(total, cell.n_samples) + 1)
    k = draws[:n_img].copy()
    k[-1] -= int(total[n_img - 1] - cell.n_samples)
    # which samples carry a held-out label: n_held_out of the slots that can
    caps = np.minimum(k, held.size)
    if caps.sum() < cell.n_held_out:
        raise ValueError(f"preset cell ({cell.split}, {cell.source}): {cell.n_held_out} held-out "
                         f"samples do not fit in {caps.sum()} held-out slots")
    pick = rng.choice(int(caps.sum()), size=cell.n_held_out, replace=False)
    h = np.bincount(np.searchsorted(np.cumsum(caps), pick, side="right"), minlength=n_img)
    if np.any(k - h > seen.size):
        raise ValueError(f"preset cell ({cell.split}, {cell.source}): an image needs more than "
                         f"{seen.size} distinct seen labels")
    lab_h = _distinct_labels(rng, held, h)
    lab_s = _distinct_labels(rng, seen, k - h)
    order = rng.random((n_img, k_max)).argsort(axis=1)
    labels = []
    for i in range(n_img):
        both = np.concatenate([lab_h[i], lab_s[i]])
        labels.append(both[order[i][order[i] < both.size]])
    return _CellPlan(si, ci, labels)


# ----------------------------------------------------------------------------
# world: directions shared by every image of a seed
# ----------------------------------------------------------------------------


@dataclass(frozen=True)
class _World:
    dim: int
    m_image: np.ndarray      # [D]
    concepts: np.ndarray     # [L, D] unit label directions u_l
    text: np.ndarray         # [L, D] text features (not normalised)
    shifts: np.ndarray       # [K, D] domain shifts s_0 + s_e of the experts (relative to |R_c|)
    casts: np.ndarray        # [3, D] unit signature directions of the degradation types


def _unit(x: np.ndarray) -> np.ndarray:
    return x / np.linalg.norm(x, axis=-1, keepdims=True)


def _off_span(x: np.ndarray, span: np.ndarray) -> np.ndarray:
    """Unit rows of `x` made orthogonal to the rows of `span` (plain unit rows if D is too small)."""
    if span.shape[0] + x.shape[0] >= span.shape[1]:
        return _unit(x)
    q, _ = np.linalg.qr(span.T)
    return _unit(x - (x @ q) @ q.T)


def _make_world(dim: int, seed: int, model: _Model) -> _World:
    rng = _seed_rng(seed, 2)
    L, G, K = len(LABELS), len(SUPER_CATEGORIES), len(EXPERTS)
    base = rng.standard_normal((2 + G + L, dim))
    if base.shape[0] <= dim:
        # orthonormal base directions: the label geometry is the same for every seed
        base = np.linalg.qr(base.T)[0].T
    else:
        base = _unit(base)
        base[1] = _unit(base[1] - (base[1] @ base[0]) * base[0])
    m_image, other, groups, own = base[0], base[1], base[2:2 + G], base[2 + G:]
    m_text = model.gap_cos * m_image + np.sqrt(1.0 - model.gap_cos ** 2) * other
    concepts = _unit(np.sqrt(model.super_share) * groups[_LABEL_GROUP] + np.sqrt(1.0 - model.super_share) * own)
    xi = model.text_sd * rng.standard_normal((L, dim))
    text = model.a_text * m_text + model.b_text * concepts + xi
    # domain shifts and degradation signatures: directions off the semantic span, so
    # that they change every score of a query alike (where D leaves room for that)
    span = np.concatenate([m_image[None], m_text[None], concepts, text])
    common = _off_span(rng.standard_normal((1, dim)), span)
    shifts = model.shift_common * common + model.shift * _off_span(rng.standard_normal((K, dim)), span)
    casts = _off_span(rng.standard_normal((len(DEGRADATIONS), dim)), span)
    f32 = lambda a: np.ascontiguousarray(a, dtype=np.float32)  # noqa: E731
    return _World(dim, f32(m_image), f32(concepts), f32(text), f32(shifts), f32(casts))


# ----------------------------------------------------------------------------
# one image
# ----------------------------------------------------------------------------


def _candidate_count(rng, model: _Model) -> int:
    c = int(round(float(rng.lognormal(model.cand_log_mean, model.cand_log_sd))))
    return min(max(c, model.cand_min), model.cand_max)


def _zero_sum(x: np.ndarray, *, axis: int) -> np.ndarray:
    """Independent errors of the experts (``x`` scaled by ``NOISE``) given that their sum is 0.

    For independent :math:`x_e \\sim N(0, s_e^2)` the conditional law given
    :math:`\\sum_e x_e = 0` is that of :math:`x_e - w_e \\sum_j x_j` with
    :math:`w_e = s_e^2 / \\sum_j s_j^2`: a low-noise expert takes almost none
    of the correction, and the expert mean (the Uniform mix) carries no error.
    """
    shape = [1] * x.ndim
    shape[axis] = len(EXPERTS)
    s = NOISE.reshape(shape).astype(x.dtype)
    x = x * s
    w = (s * s) / np.sum(NOISE * NOISE, dtype=np.float64).astype(x.dtype)
    return x - w * x.sum(axis=axis, keepdims=True)


def _image(world: _World, labels: np.ndarray, source_index: int, rng: np.random.Generator,
           model: _Model):
    """Candidates of one image: raw [C, D], experts [C, K, D] (float32), iou [k, C] (float32)."""
    K, D = len(EXPERTS), world.dim
    k = labels.size
    C = _candidate_count(rng, model)
    uni = lambda lohi, size=None: rng.uniform(lohi[0], lohi[1], size)  # noqa: E731

    # masks of each object: near matches and partials, within the budget
    n_near = 1 + (rng.random(k) < model.p_two_near).astype(np.int64)
    n_part = 1 + rng.poisson(model.part_mean - 1.0, k)
    while n_near.sum() + n_part.sum() > C - 3:
        j = int(np.argmax(n_part))
        if n_part[j] > 0:
            n_part[j] -= 1
        else:
            n_near[int(np.argmax(n_near))] -= 1
    rest = C - int(n_near.sum() + n_part.sum())
    n_dis = min(int(rng.poisson(model.distractor_mean)), rest // 2)
    n_frag = int(rng.binomial(rest - n_dis, model.p_fragment))
    n_bg = rest - n_dis - n_frag
    # roles: 0 near match, 1 partial, 3 fragment, 4 distractor, 5 background
    owner = np.concatenate([np.repeat(np.arange(k), n_near), np.repeat(np.arange(k), n_part),
                            rng.integers(0, k, n_frag), rng.integers(0, k, n_dis),
                            np.zeros(n_bg, np.int64)])
    role = np.concatenate([np.zeros(n_near.sum(), np.int64), np.ones(n_part.sum(), np.int64),
                           np.full(n_frag, 3), np.full(n_dis, 4), np.full(n_bg, 5)])
    perm = rng.permutation(C)
    owner, role = owner[perm], role[perm]

    # IoU with each object and concept content (label -> amount) of each mask
    visibility = uni(model.visibility, k)
    iou = np.zeros((k, C), dtype=np.float64)
    z0 = np.zeros((C, len(LABELS)), dtype=np.float64)
    rows = np.arange(C)
    obj_label, vis = labels[owner], visibility[owner]
    near, part, frag = role == 0, role == 1, role == 3
    iou[owner[near], rows[near]] = uni((0.7, 0.95), near.sum())
    z0[rows[near], obj_label[near]] = vis[near] * uni(model.near_content, near.sum())
    superset = part & (rng.random(C) < model.p_superset)
    subset = part & ~superset
    iou[owner[part], rows[part]] = uni((0.1, 0.6), part.sum())
    z0[rows[subset], obj_label[subset]] = vis[subset] * uni(model.part_content, subset.sum())
    z0[rows[superset], obj_label[superset]] = vis[superset] * (0.35 + 0.6 * iou[owner[superset], rows[superset]])
    iou[owner[frag], rows[frag]] = uni((0.002, 0.05), frag.sum())
    z0[rows[frag], obj_label[frag]] = vis[frag] * uni(model.fragment_content, frag.sum())
    if k > 1:  # a superset may touch a second object
        touch = superset & (rng.random(C) < 0.3)
        other = (owner + rng.integers(1, k, C)) % k
        iou[other[touch], rows[touch]] = uni((0.01, 0.1), touch.sum())
    # look-alike distractors: another instance of the label, or its super-category
    for c in np.flatnonzero(role == 4):
        lab = obj_label[c]
        mates = np.flatnonzero(_LABEL_GROUP == _LABEL_GROUP[lab])
        mates = mates[mates != lab]
        if mates.size and rng.random() >= model.p_same_label:
            lab = mates[rng.integers(0, mates.size)]
        z0[c, lab] += uni(model.visibility) * uni(model.distractor_content)
    # background stuff (seabed, plants) in background masks and supersets
    stuff = np.flatnonzero(np.isin(_LABEL_GROUP, _STUFF_GROUPS))
    own = np.intersect1d(stuff, [_LABEL_INDEX[n] for n in SOURCE_LABELS[SOURCES[source_index]]])
    stuff = own if own.size else stuff
    has_stuff = ((role == 5) | superset) & (rng.random(C) < model.p_stuff)
    z0[rows[has_stuff], stuff[rng.integers(0, stuff.size, has_stuff.sum())]] += uni(
        model.stuff_content, has_stuff.sum())

    # degradation: the image's water type and a per-mask deviation
    severity = rng.beta(*model.severity_beta)
    mix = rng.dirichlet(np.full(len(DEGRADATIONS), model.type_dirichlet))
    delta = severity * mix[None, :] * np.exp(model.mask_log_sd * rng.standard_normal((C, len(DEGRADATIONS))))
    d = delta.sum(1)
    cap = np.minimum(1.0, model.max_degradation / np.maximum(d, 1e-12))
    delta, d = delta * cap[:, None], d * cap

    # concept evidence on the labels present (the rest is zero), Raw and experts
    P = np.flatnonzero(z0.any(0) | np.isin(np.arange(len(LABELS)), labels))
    base = z0[:, P] * (1.0 - d)[:, None]                                # [C, P]
    keep = ((1.0 - model.distort_scale * DISTORTION)[:, _LABEL_GROUP[P]]
            * (1.0 - model.cost_scale * COST)[:, None])                # [K, P]
    m = ((1.0 - d)[:, None] + model.restore_scale * (delta @ EFFICACY.T))[:, :, None] * keep[None]
    ratio = m / m.mean(axis=1, keepdims=True)                            # [C, K, P], mean 1 over experts
    zeta = model.zeta_sd * rng.standard_normal((C, P.size))
    eps = _zero_sum(model.eps_sd * rng.standard_normal((C, K, P.size)), axis=1)
    eta = _zero_sum(model.eta_sd * rng.standard_normal((K, P.size)), axis=0)
    z = np.empty((C, K + 1, P.size), dtype=np.float64)
    z[:, 0] = base + zeta
    z[:, 1:] = (1.0 + model.consensus_gain) * base[:, None, :] * ratio + zeta[:, None, :] + eps + eta[None]

    # D-dimensional features; isotropic noise has iid uniform coordinates of unit variance
    # (a quarter of the cost of Gaussian draws; its projections are Gaussian by the CLT)
    # degradation signatures (colour cast, haze, darkness), partly removed by the experts:
    # three more coefficients on the signature directions
    left = delta[:, None, :] * (1.0 - np.minimum(1.0, model.restore_scale * EFFICACY))[None]
    coef = np.concatenate([z, model.cast * np.concatenate([delta[:, None, :], left], axis=1)], axis=2)
    basis = np.concatenate([world.concepts[P], world.casts])
    feats = np.einsum("np,pd->nd", coef.reshape(C * (K + 1), -1).astype(np.float32), basis)
    feats = feats.reshape(C, K + 1, D)
    feats += np.float32(model.a_image) * world.m_image
    noise = rng.random((C, K + 1, D), dtype=np.float32)
    noise -= np.float32(0.5)
    noise *= np.float32(np.sqrt(12.0))
    feats += np.float32(model.nuisance_sd) * noise[:, :1]
    # the experts' own noise (zero-sum, see _zero_sum) and domain shifts, proportional to |R_c|
    own = noise[:, 1:]
    own *= (np.float32(model.expert_sd) * NOISE.astype(np.float32))[None, :, None]
    total = own.sum(axis=1)
    for e, w in enumerate(NOISE ** 2 / np.sum(NOISE ** 2)):
        own[:, e] -= np.float32(w) * total
    own += world.shifts
    own *= np.linalg.norm(feats[:, 0], axis=1)[:, None, None]
    feats[:, 1:] += own
    return feats[:, 0], feats[:, 1:], iou.astype(np.float32)


# ----------------------------------------------------------------------------
# public API
# ----------------------------------------------------------------------------


@dataclass(frozen=True)
class SynthQueries:
    """The queries of a synthetic cache: one per label.

    Attributes
    ----------
    text : ndarray [n_queries, D]
        Text features in the preset's dtype (not unit length).
    labels : tuple of str
        :data:`LABELS`, the query of index q has label ``labels[q]``.
    """

    text: np.ndarray
    labels: tuple[str, ...]


@dataclass(frozen=True, eq=False)
class SynthChunk:
    """A chunk of consecutive images of a synthetic cache, with their samples.

    Attributes
    ----------
    image_start : int
        Index (in the written cache) of the chunk's first image.
    image_ids : tuple of str
        ``"<split>/<source>/<index in cell>"`` per image.
    counts : ndarray of int64 [n_images]
        Candidates per image.
    raw : ndarray [n_candidates, D]
        Raw features of the candidates, image after image (preset dtype).
    experts : ndarray [n_candidates, K, D]
        Expert features, experts in :data:`EXPERTS` order.
    sample_image, sample_query : ndarray of int64 [n_samples]
        Image (cache index) and query of each sample.
    iou : ndarray of float32 [n_pairs]
        IoU lists of the samples, concatenated in sample order.
    iou_offsets : ndarray of int64 [n_samples + 1]
        Sample s owns ``iou[iou_offsets[s]:iou_offsets[s+1]]`` (chunk-local).
    split, source : ndarray of str [n_samples]
    queries : SynthQueries
        The (same) queries of the whole cache.
    """

    image_start: int
    image_ids: tuple[str, ...]
    counts: np.ndarray
    raw: np.ndarray
    experts: np.ndarray
    sample_image: np.ndarray
    sample_query: np.ndarray
    iou: np.ndarray
    iou_offsets: np.ndarray
    split: np.ndarray
    source: np.ndarray
    queries: SynthQueries = field(repr=False)

    @property
    def n_images(self) -> int:
        return int(self.counts.shape[0])

    @property
    def n_samples(self) -> int:
        return int(self.sample_image.shape[0])


def synth_queries(preset, *, seed: int = 0) -> SynthQueries:
    """The text features of the 59 queries of `preset` for `seed`."""
    preset, seed = _preset_iv(preset), _seed_iv(seed)
    world = _make_world(preset.dim, seed, _MODEL)
    return SynthQueries(world.text.astype(preset.dtype), LABELS)


def iter_synth_chunks(preset, *, seed: int = 0, split_mode: str = "random", splits=None,
                      images_per_chunk: int = 64, model: _Model | None = None) -> Iterator[SynthChunk]:
    """Generate a synthetic cache in memory, chunk by chunk (the pure generator).

    Parameters
    ----------
    preset : str or Preset
        A name of :data:`PRESETS` or a :class:`Preset`.
    seed : int
        Root seed; the same seed gives the same arrays whatever the chunking.
    split_mode : {"random", "category-disjoint"}
        ``category-disjoint`` leaves out the train and val samples whose label
        is in :data:`HELD_OUT` (and images left without samples).
    splits : sequence of str, optional
        Generate only these splits (default: all). Images are indexed as if
        only these splits were written.
    images_per_chunk : int
        Generated images per chunk (memory: about ``84 * (K+1) * D * 4``
        bytes per image in flight). The arrays do not depend on it.
    model : optional
        Private: the latent model's parameters, for calibration studies
        (default: the calibrated ones).

    Yields
    ------
    SynthChunk
        Consecutive images with their samples, in cache order: splits in
        :data:`SPLITS` order, then sources in :data:`SOURCES` order.
    """
    preset, seed, split_mode, splits, images_per_chunk = _iter_synth_chunks_iv(
        preset, seed, split_mode, splits, images_per_chunk)
    model = _MODEL if model is None else model
    world = _make_world(preset.dim, seed, model)
    queries = SynthQueries(world.text.astype(preset.dtype), LABELS)
    jobs = []  # (cell, cell plan, image index in cell, kept sample positions)
    for cell in preset.cells:
        if cell.split not in splits:
            continue
        plan = _plan_cell(cell, seed, model)
        drop = split_mode == "category-disjoint" and cell.split != "test"
        for j, labs in enumerate(plan.labels):
            keep = ~_HELD_OUT_MASK[labs] if drop else np.ones(labs.size, dtype=bool)
            if keep.any():
                jobs.append((cell, plan, j, keep))
    next_image = 0
    for start in range(0, len(jobs), images_per_chunk):
        batch = jobs[start:start + images_per_chunk]
        raws, experts, counts, ids = [], [], [], []
        s_img, s_q, ious, s_split, s_src = [], [], [], [], []
        for b, (cell, plan, j, keep) in enumerate(batch):
            labs = plan.labels[j]
            rng = _seed_rng(seed, 1, plan.split_index, plan.source_index, j)
            raw, exp, iou = _image(world, labs, plan.source_index, rng, model)
            raws.append(raw.astype(preset.dtype))
            experts.append(exp.astype(preset.dtype))
            counts.append(raw.shape[0])
            ids.append(f"{cell.split}/{cell.source}/{j:06d}")
            for o in np.flatnonzero(keep):
                s_img.append(next_image + b)
                s_q.append(int(labs[o]))
                ious.append(iou[o])
                s_split.append(cell.split)
                s_src.append(cell.source)
        counts = np.asarray(counts, dtype=np.int64)
        lengths = counts[np.asarray(s_img, dtype=np.int64) - next_image]
        iou_offsets = np.zeros(len(s_img) + 1, dtype=np.int64)
        np.cumsum(lengths, out=iou_offsets[1:])
        yield SynthChunk(
            image_start=next_image, image_ids=tuple(ids), counts=counts,
            raw=np.concatenate(raws), experts=np.concatenate(experts),
            sample_image=np.asarray(s_img, dtype=np.int64), sample_query=np.asarray(s_q, dtype=np.int64),
            iou=np.concatenate(ious).astype(np.float32), iou_offsets=iou_offsets,
            split=np.asarray(s_split, dtype=str), source=np.asarray(s_src, dtype=str), queries=queries)
        next_image += len(batch)


def count_images(preset, *, seed: int = 0, split_mode: str = "random", splits=None) -> int:
    """Number of images :func:`iter_synth_chunks` yields (from the plan, no generation)."""
    preset, seed, split_mode, splits, _ = _iter_synth_chunks_iv(preset, seed, split_mode, splits, 1)
    n = 0
    for cell in preset.cells:
        if cell.split in splits:
            for labs in _plan_cell(cell, seed, _MODEL).labels:
                drop = split_mode == "category-disjoint" and cell.split != "test"
                n += bool((~_HELD_OUT_MASK[labs]).any() if drop else labs.size)
    return n


def _chunk_stats(chunk: SynthChunk):
    """Gram [n_cand, K+1, K+1] and per-pair dots [n_pairs, K+1] of a chunk, as `reduce_cache` computes them."""
    from qmsr_oracle._stats import candidate_gram, image_dots, unit_rows

    K = chunk.experts.shape[1]
    # the stored dtype first, exactly as the cache holds the features
    dtype = np.float16 if chunk.raw.dtype == np.float16 else np.float32
    gram, v, norm = candidate_gram(chunk.raw.astype(dtype, copy=False), chunk.experts.astype(dtype, copy=False))
    text = unit_rows(chunk.queries.text.astype(dtype, copy=False))
    starts = np.concatenate([[0], np.cumsum(chunk.counts)])
    a = np.empty((chunk.iou.shape[0], K + 1), dtype=np.float64)
    # as reduce_cache does: one product per image with its samples' queries, in sample order
    by_image = np.argsort(chunk.sample_image, kind="stable")
    images = chunk.sample_image[by_image]
    for grp in np.split(by_image, np.flatnonzero(np.diff(images)) + 1):
        if grp.size == 0:
            continue
        i = chunk.sample_image[grp[0]] - chunk.image_start
        dots = image_dots(v, norm, starts[i], starts[i + 1], text[chunk.sample_query[grp]])
        for j, s in enumerate(grp):
            a[chunk.iou_offsets[s]:chunk.iou_offsets[s + 1]] = dots[:, :, j]
    return gram, a


def synth_stats(preset, *, seed: int = 0, split_mode: str = "random", splits=None,
                images_per_chunk: int = 64, progress: bool = False):
    """Sufficient statistics of a synthetic cache, computed in memory (no file).

    The same numbers as ``reduce_cache(generate(...))``: features are
    rounded to the preset's dtype, then reduced in float64 chunk by chunk, so
    memory holds only the statistics (``(K+1)^2`` floats per candidate and
    ``K+1`` per pair) and one chunk of features.

    Parameters
    ----------
    preset, seed, split_mode, splits, images_per_chunk
        As in :func:`iter_synth_chunks`.
    progress : bool
        A tqdm bar (images) on stderr.

    Returns
    -------
    qmsr_oracle.Stats
        With ``cache_path=None``.
    """
    from qmsr_oracle._progress import progress_bar
    from qmsr_oracle._stats import Stats

    preset, seed, split_mode, splits, images_per_chunk = _iter_synth_chunks_iv(
        preset, seed, split_mode, splits, images_per_chunk)
    bar = progress_bar(total=count_images(preset, seed=seed, split_mode=split_mode, splits=splits),
                       desc=f"synth {preset.name}", unit="img", enable=progress)
    parts = {k: [] for k in ("gram", "a", "counts", "image", "query", "iou", "lengths", "split", "source")}
    try:
        for chunk in iter_synth_chunks(preset, seed=seed, split_mode=split_mode, splits=splits,
                                       images_per_chunk=images_per_chunk):
            gram, a = _chunk_stats(chunk)
            for key, value in [("gram", gram), ("a", a), ("counts", chunk.counts),
                               ("image", chunk.sample_image), ("query", chunk.sample_query),
                               ("iou", chunk.iou), ("lengths", np.diff(chunk.iou_offsets)),
                               ("split", chunk.split), ("source", chunk.source)]:
                parts[key].append(value)
            bar.update(chunk.n_images)
    finally:
        bar.close()
    K = len(EXPERTS)
    cat = lambda key, empty: np.concatenate(parts[key]) if parts[key] else empty  # noqa: E731
    offsets = lambda n: np.concatenate([[0], np.cumsum(n)]).astype(np.int64)  # noqa: E731
    return Stats(
        experts=EXPERTS,
        gram=cat("gram", np.zeros((0, K + 1, K + 1))),
        a=cat("a", np.zeros((0, K + 1))),
        candidate_offsets=offsets(cat("counts", np.zeros(0, np.int64))),
        sample_image=cat("image", np.zeros(0, np.int64)),
        sample_query=cat("query", np.zeros(0, np.int64)),
        iou_offsets=offsets(cat("lengths", np.zeros(0, np.int64))),
        iou=cat("iou", np.zeros(0, np.float32)),
        split=cat("split", np.zeros(0, dtype=str)),
        source=cat("source", np.zeros(0, dtype=str)),
        query_labels=np.array(LABELS, dtype=str),
        cache_path=None,
    )


def generate(preset, *, seed: int = 0, split_mode: str = "random", out, progress: bool = False,
             images_per_chunk: int = 64) -> pathlib.Path:
    """Generate a synthetic cache and stream it to an HDF5 file (v1 format).

    Parameters
    ----------
    preset : str or Preset
        A name of :data:`PRESETS` (``tiny``, ``small``, ``medium``,
        ``paper-test``, ``paper``) or a :class:`Preset`.
    seed : int
    split_mode : {"random", "category-disjoint"}
    out : str or os.PathLike
        Output file; written to a temporary file and renamed when complete.
    progress : bool
        Show a tqdm progress bar (images) on stderr.
    images_per_chunk : int
        Images generated and written at a time (bounds memory).

    Returns
    -------
    pathlib.Path
        The written cache.
    """
    from qmsr_oracle.cache import CacheWriter
    from qmsr_oracle._progress import progress_bar

    preset, seed, split_mode, _, images_per_chunk = _iter_synth_chunks_iv(
        preset, seed, split_mode, None, images_per_chunk)
    out = _out_iv(out)
    total = count_images(preset, seed=seed, split_mode=split_mode)
    bar = progress_bar(total=total, desc=f"synth {preset.name}", unit="img", enable=progress)
    try:
        with CacheWriter(out, experts=EXPERTS, dim=preset.dim, dtype=preset.dtype) as writer:
            queries = synth_queries(preset, seed=seed)
            writer.add_queries(queries.text, queries.labels)
            for chunk in iter_synth_chunks(preset, seed=seed, split_mode=split_mode,
                                           images_per_chunk=images_per_chunk):
                writer.add_images(chunk.raw, chunk.experts, chunk.counts, image_ids=chunk.image_ids)
                writer.add_samples(chunk.sample_image, chunk.sample_query, chunk.iou,
                                   split=chunk.split, source=chunk.source)
                bar.update(chunk.n_images)
            path = writer.close()
    finally:
        bar.close()
    return path


# ----------------------------------------------------------------------------
# input validation
# ----------------------------------------------------------------------------


def _preset_iv(preset) -> Preset:
    if isinstance(preset, Preset):
        return preset
    if not isinstance(preset, str):
        raise TypeError(f"`preset` must be a preset name or a Preset, got {type(preset).__name__}")
    if preset not in PRESETS:
        raise ValueError(f"`preset`: unknown preset `{preset}`; choose one of {', '.join(sorted(PRESETS))}")
    return PRESETS[preset]


def _seed_iv(seed) -> int:
    if isinstance(seed, (bool, np.bool_)) or not isinstance(seed, numbers.Integral):
        raise TypeError(f"`seed` must be an integer, got {type(seed).__name__}")
    if seed < 0:
        raise ValueError(f"`seed` must be >= 0, got {seed}")
    return int(seed)


def _split_mode_iv(split_mode) -> str:
    if split_mode not in SPLIT_MODES:
        raise ValueError(f"`split_mode` must be one of {', '.join(SPLIT_MODES)}, got {split_mode!r}")
    return split_mode


def _iter_synth_chunks_iv(preset, seed, split_mode, splits, images_per_chunk):
    preset = _preset_iv(preset)
    seed = _seed_iv(seed)
    split_mode = _split_mode_iv(split_mode)
    if splits is None:
        splits = SPLITS
    else:
        if isinstance(splits, str):
            splits = (splits,)
        splits = tuple(splits)
        for s in splits:
            if s not in SPLITS:
                raise ValueError(f"`splits`: unknown split {s!r}; choose from {', '.join(SPLITS)}")
    if isinstance(images_per_chunk, (bool, np.bool_)) or not isinstance(images_per_chunk, numbers.Integral):
        raise TypeError(f"`images_per_chunk` must be an integer, got {type(images_per_chunk).__name__}")
    if images_per_chunk < 1:
        raise ValueError(f"`images_per_chunk` must be >= 1, got {images_per_chunk}")
    return preset, seed, split_mode, splits, int(images_per_chunk)


def _out_iv(out) -> pathlib.Path:
    if out is None:
        raise TypeError("`out` is required: the path of the cache to write")
    path = pathlib.Path(out)
    if path.is_dir():
        raise ValueError(f"`out` must be a file path, found the folder `{path}`")
    return path
