"""Calibrated synthetic feature caches: the project's built-in default data.

No real feature cache ships with the toolkit (the paper's CLIP features of
COU, TrashCan, UIIS10K and USIS10K need the model hub), so this package
generates caches in the v1 format (``../shared/cache-format.md``) from a
latent model of underwater open-vocabulary retrieval, calibrated to the
paper's Table 1 (Raw, fixed experts, Uniform-9) and Table 4 (privileged
oracle action spaces) on the test split.

Modules: ``labels`` (sources, splits, the 59 query labels), ``model`` (the
latent model: experts, degradation, one image's features), ``presets`` (the
registry :data:`PRESETS` of cache sizes) and ``generator`` (plan, chunks,
statistics and the file writer).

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

from qmsr_oracle.synth.generator import (
    GENERATOR_VERSION, GENERATOR_VERSIONS, SynthChunk, SynthQueries, count_images, generate, iter_synth_chunks,
    synth_queries, synth_stats,
)
from qmsr_oracle.synth.labels import (
    HELD_OUT, LABEL_MERGES, LABELS, SOURCE_LABELS, SOURCES, SPLITS, SUPER_CATEGORIES,
)
from qmsr_oracle.synth.model import COST, DEGRADATIONS, DISTORTION, EFFICACY, EXPERTS, NOISE
from qmsr_oracle.synth.presets import PRESETS, SPLIT_MODES, Cell, Preset

__all__ = [
    "COST",
    "DEGRADATIONS",
    "DISTORTION",
    "EFFICACY",
    "EXPERTS",
    "GENERATOR_VERSION",
    "GENERATOR_VERSIONS",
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
