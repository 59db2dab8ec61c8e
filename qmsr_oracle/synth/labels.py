"""The vocabulary of the synthetic benchmark: sources, splits and query labels.

59 query labels (:data:`LABELS`) from the four source data sets
(:data:`SOURCES`), each in one of 11 super-categories
(:data:`SUPER_CATEGORIES`); :data:`LABEL_MERGES` says which class names of
different sources are one label, :data:`HELD_OUT` which eight labels the
category-disjoint split mode keeps out of train and val.
"""

from __future__ import annotations

import numpy as np

__all__ = ["SOURCES", "SPLITS", "SUPER_CATEGORIES", "LABELS", "LABEL_MERGES", "HELD_OUT",
           "SOURCE_LABELS"]

SOURCES = ("COU", "TrashCan", "UIIS10K", "USIS10K")
SPLITS = ("train", "val", "test")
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
