"""The latent model of the synthetic benchmark: experts, degradation and one image.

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

*Version 2: a visible part (the default).* In version 1 every per-mask
expert error :math:`\\varepsilon_{ce}` is invisible to a router (its inputs
are Raw and the text), so no student can learn which expert helps which mask.
Version 2 adds a visible part acting on the mask's content,

.. math::

    \\varepsilon^{(2)}_{ce,l} = \\varepsilon_{ce,l}
        + \\sigma\\,\\sqrt{\\tfrac{v}{1 - v}}\\;\\frac{(1 - d_c)\\,z^0_{c,l}}{z_{ref}}\\; h_{ce,g(l)},
    \\qquad
    h_{ce,g} = \\sqrt{w_m}\\,\\frac{A_e \\cdot (\\delta_c - \\bar\\delta)}{s_m}
        + \\sqrt{w_i}\\,\\frac{A_e \\cdot \\bar\\delta}{s_i}
        + \\sqrt{w_q}\\,\\frac{B_{e,g}}{s_q},

with :math:`\\sigma` the invisible error's scale (``eps_sd`` times the RMS of
``NOISE``), :math:`A` and :math:`B` the restoration and fidelity tables
(``EFFICACY`` and ``-DISTORTION``, each centred over experts and over types
or categories, so no expert gains on average and the Uniform mix is
unchanged), :math:`\\bar\\delta` the image's mean degradation over its masks,
and :math:`s_m, s_i, s_q` the terms' standard deviations over the model's
population. :math:`h` is a function of what the router sees: how the mask's
degradation departs from its image's (the mask's signature is in its Raw
feature, the image's in its neighbours'), the image's water type, and the
query's super-category (in its text feature). So the preferred expert varies
across the masks of one image and across the queries of one image (the
paper's Fig. 1 and Table 3). **The one knob is** ``visible_share`` :math:`v \\in
[0, 1)`: the share of the per-mask error's variance that is visible, at the
reference content :math:`z_{ref}` (``visible_ref``, a typical attenuated
near match); the invisible part keeps version 1's scale. Version 2 also
makes a mask's degradation signature in Raw stronger (``cast`` 1.0 instead
of 0.3; Raw's ranking barely moves, the signature being orthogonal to the
text), so that the router can read it; :math:`v = 0` with version 1's
``cast`` gives version 1's arrays bit for bit. The weights :math:`w_m`
(``visible_mask_weight``), :math:`w_q` (``visible_query_weight``) and
:math:`w_i = 1 - w_m - w_q` say how much of the visible signal is per mask, per
query category and per image (a shared router, one expert per sample, can
use only the last two). A v2 cache records ``generator_version`` and
``visible_share`` and, per pair, the visible part's best expert and its gain
(``samples/visible_expert``, ``samples/visible_gain``: the ground truth of the
learnable-share study, ``benchmarks/learnable_share.py``). The generator
never reads the router, the oracle or the labels of any split; ``v`` and the
weights were chosen with ``benchmarks/calibration.py --router`` against the
paper's routing results (``docs/results/calibration.md``).

The retrieval score of a fused feature is :math:`\\cos(F_c, T)` (paper
Eq. 7-10). The parameters were calibrated with
``benchmarks/calibration.py``: on the test split, Raw NDCG@10 about 0.465,
the best fixed expert (SLURPP) 1-2 % below it, Uniform-9 within 0.5 %, the
exact unrestricted oracle about 0.83 and the single-expert space about 99 %
of its gain.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np

from qmsr_oracle.synth.labels import (
    _LABEL_GROUP, _LABEL_INDEX, _STUFF_GROUPS, LABELS, SOURCE_LABELS, SOURCES, SUPER_CATEGORIES,
)

__all__ = ["EXPERTS", "DEGRADATIONS", "EFFICACY", "DISTORTION", "COST", "NOISE", "GENERATOR_VERSION",
           "GENERATOR_VERSIONS", "base_model"]

EXPERTS = ("FUnIE-GAN", "U-Shape Transformer", "UColor", "Semi-UIR", "PUGAN", "WF-Diff",
           "WaterMamba", "SS-UIE", "SLURPP")
DEGRADATIONS = ("color cast", "haze", "low light")


def _seed_rng(seed: int, *key: int) -> np.random.Generator:
    return np.random.Generator(np.random.PCG64(np.random.SeedSequence(seed, spawn_key=key)))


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
    # generator version 2: part of each expert's per-mask error is visible to a router
    version: int = 1               # 1: every per-mask error is invisible (the first calibration)
    visible_share: float = 0.0     # v in [0, 1): share of the per-mask error's variance that is visible
    visible_mask_weight: float = 0.8   # visible signal: the mask's departure from its image's degradation
    visible_query_weight: float = 0.1  # visible signal: the query's super-category (the rest: the water type)
    visible_ref: float = 0.35      # attenuated content at which the visible share is exactly v

    def __post_init__(self):
        if not 0.0 <= self.visible_share < 1.0:
            raise ValueError(f"`visible_share` must be in [0, 1); found {self.visible_share!r}")
        w = (self.visible_mask_weight, self.visible_query_weight)
        if not (min(w) >= 0.0 and sum(w) <= 1.0):
            raise ValueError(f"`visible_mask_weight` and `visible_query_weight` must be >= 0 with a sum <= 1; "
                             f"found {w[0]!r} and {w[1]!r}")
        if not self.visible_ref > 0.0:
            raise ValueError(f"`visible_ref` must be > 0; found {self.visible_ref!r}")


_MODEL = _Model()

#: Generator versions :func:`base_model` knows; caches record theirs (root attribute ``generator_version``).
GENERATOR_VERSIONS = (1, 2)
#: The version written by default.
GENERATOR_VERSION = 2

#: Version 2's calibrated model (see the module docstring): 85 % of the per-mask error visible, mostly per
#: mask (its degradation's departure from its image's), and a degradation signature in Raw about three
#: times version 1's, so that a router can read a mask's degradation from its Raw feature.
_MODEL_V2 = _Model(version=2, visible_share=0.85, visible_mask_weight=0.8, visible_query_weight=0.1, cast=1.0)


def base_model(version: int | None = None) -> _Model:
    """The calibrated latent model of generator `version` (None: :data:`GENERATOR_VERSION`)."""
    version = GENERATOR_VERSION if version is None else version
    if isinstance(version, bool) or not isinstance(version, (int, np.integer)) or version not in GENERATOR_VERSIONS:
        raise ValueError(f"`generator_version` must be one of {', '.join(map(str, GENERATOR_VERSIONS))}; "
                         f"found {version!r}")
    return _MODEL if version == 1 else _MODEL_V2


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


def _doubly_centred(a: np.ndarray) -> np.ndarray:
    """`a` minus its row and column means (plus the grand mean): zero-sum over both axes."""
    return a - a.mean(axis=0, keepdims=True) - a.mean(axis=1, keepdims=True) + a.mean()


#: The visible signal's tables: relative restoration strength of each expert per
#: degradation type, and relative fidelity per super-category (both zero-sum over
#: the experts and over the types or categories, so no expert gains on average).
_VIS_RESTORE = _frozen(_doubly_centred(EFFICACY))
_VIS_FIDELITY = _frozen(-_doubly_centred(DISTORTION))


def _mask_degradation(rng, n_images: int, n_masks: int, model: _Model) -> np.ndarray:
    """Degradation [n_images, n_masks, T] of masks under the model's law (as :func:`_image` draws it)."""
    T = len(DEGRADATIONS)
    severity = rng.beta(*model.severity_beta, size=n_images)
    mix = rng.dirichlet(np.full(T, model.type_dirichlet), size=n_images)
    delta = (severity[:, None, None] * mix[:, None, :]
             * np.exp(model.mask_log_sd * rng.standard_normal((n_images, n_masks, T))))
    d = delta.sum(-1, keepdims=True)
    return delta * np.minimum(1.0, model.max_degradation / np.maximum(d, 1e-12))


@functools.lru_cache(maxsize=16)
def _visible_scales(model: _Model) -> tuple[float, float, float]:
    """Standard deviations of the visible signal's three terms over the model's population.

    The mask and image terms' are estimated from 2,000 images of 40 masks under the model's degradation
    law (a fixed seed, so every world of one model shares them); the query term's is its table's.
    """
    delta = _mask_degradation(_seed_rng(0, 9), 2000, 40, model)
    image = delta.mean(axis=1, keepdims=True)
    return (float(np.std((delta - image) @ _VIS_RESTORE.T)), float(np.std(image @ _VIS_RESTORE.T)),
            float(np.std(_VIS_FIDELITY)))


def _visible_signal(delta: np.ndarray, groups: np.ndarray, model: _Model) -> np.ndarray:
    """The visible part of each expert's effect, [C, K, P]: unit variance, zero-sum over the experts.

    A function of what a router sees: how the mask's degradation departs from its image's (the mask's
    signature is in its Raw feature, the image's in the others'), the image's water type, and the
    super-category of the label (the query's, in its text feature), mixed with the weights
    ``visible_mask_weight``, ``1 - visible_mask_weight - visible_query_weight`` and
    ``visible_query_weight``. No expert gains on average over the population.
    """
    s_mask, s_image, s_query = _visible_scales(model)
    w_mask, w_query = model.visible_mask_weight, model.visible_query_weight
    w_image = max(0.0, 1.0 - w_mask - w_query)
    image = delta.mean(axis=0, keepdims=True)
    restore = (((delta - image) @ _VIS_RESTORE.T) * (np.sqrt(w_mask) / s_mask)
               + (image @ _VIS_RESTORE.T) * (np.sqrt(w_image) / s_image))              # [C, K]
    fidelity = _VIS_FIDELITY[:, groups] * (np.sqrt(w_query) / s_query)                  # [K, P]
    return restore[:, :, None] + fidelity[None]


def _image(world: _World, labels: np.ndarray, source_index: int, rng: np.random.Generator,
           model: _Model, *, side: bool = False):
    """Candidates of one image: raw [C, D], experts [C, K, D] (float32), iou [k, C] (float32).

    With `side` (version 2), also the ground truth of the visible part: per object and candidate,
    the expert whose visible signal on the object's label is the largest ([k, C] int64; a function
    of what a router sees) and its effect at full strength ([k, C] float32: the change of the label's
    evidence, zero where the mask shows none of the label).
    """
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
    visible = None
    if model.version >= 2:
        # the per-mask error splits into a visible part (a function of the mask's degradation and
        # the label's super-category, acting on the mask's content) and the invisible rest
        # (the invisible part keeps version 1's scale, so the share v sets the visible part's)
        v = model.visible_share
        h = _visible_signal(delta, _LABEL_GROUP[P], model)
        scale = model.eps_sd * np.sqrt(np.mean(NOISE * NOISE) * v / (1.0 - v)) / model.visible_ref
        visible = scale * base[:, None, :] * h                               # [C, K, P]
        eps = eps + visible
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
    if not side:
        return feats[:, 0], feats[:, 1:], iou.astype(np.float32)
    if visible is None:
        raise ValueError("the visible ground truth needs generator version 2")
    col = np.searchsorted(P, labels)                                       # each object's label among P
    best = np.argmax(h[:, :, col], axis=1)                                 # [C, k]: a function of the visible
    gain = np.take_along_axis(visible[:, :, col], best[:, None, :], axis=1)[:, 0]  # [C, k]: 0 without content
    return (feats[:, 0], feats[:, 1:], iou.astype(np.float32),
            (best.T.astype(np.int64), gain.T.astype(np.float32) + np.float32(0.0)))  # no signed zeros

