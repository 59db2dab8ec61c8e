"""The ``Examples:`` section of every command's ``--help``, in one place.

Keyed by the command's words (``"report all"``); :func:`qmsr_oracle.cli._main.build_parser`
sets each parser's epilog from here, and ``tests/test_cli_help.py`` checks that every command
has one. Each line is a command a user can paste, followed by what it does.
"""

from __future__ import annotations

__all__ = ["EXAMPLES", "epilog"]

EXAMPLES: dict[str, tuple[tuple[str, str], ...]] = {
    "": (
        ("qmsr-oracle solve --space single", "the exact single-expert oracle on the built-in data"),
        ("qmsr-oracle report all --out reports/", "every table and analysis as one HTML page"),
        ("qmsr-oracle solve --help", "the options of one command"),
    ),
    "solve": (
        ("qmsr-oracle solve --space single", "exact oracle on the built-in data (test split)"),
        ("qmsr-oracle solve --cache my.h5 --space unrestricted --experts SLURPP,UColor --json",
         "a subset of experts, one JSON object"),
        ("qmsr-oracle solve --cache my.h5 --space single --split train --out targets.h5",
         "distillation targets of the train split"),
        ("qmsr-oracle solve --cache my.stats.h5 --space single,unrestricted --out targets/",
         "two spaces, one load: targets/targets-single.h5, targets/targets-unrestricted.h5"),
        ("qmsr-oracle solve --space single --solver surrogate", "the LambdaNDCG@10 surrogate (`--surrogate paper`: the paper's options)"),
    ),
    "reduce": (
        ("qmsr-oracle reduce --cache my.h5 --out my.stats.h5", "statistics that every other command accepts"),
        ("qmsr-oracle reduce --cache my.h5 --split test --out my-test.stats.h5", "the test split only"),
    ),
    "synth": (
        ("qmsr-oracle synth --preset medium --seed 0 --out medium.h5", "a calibrated synthetic cache"),
        ("qmsr-oracle synth --preset small --split-mode category-disjoint --out small-cd.h5",
         "held-out labels for the unseen-category protocol"),
        ("qmsr-oracle synth --preset small --visible-share 0.5 --out small-v05.h5",
         "less of the experts' effects visible to a router"),
        ("qmsr-oracle synth --preset small --generator-version 1 --out small-v1.h5",
         "the first model (every per-mask effect invisible)"),
    ),
    "report": (
        ("qmsr-oracle report all --out reports/", "the whole HTML page"),
        ("qmsr-oracle report baselines --cache my.h5", "Table 1's rows"),
        ("qmsr-oracle report all --help", "the options of one report"),
    ),
    "report baselines": (
        ("qmsr-oracle report baselines", "Raw, each fixed expert and Uniform on the built-in data"),
        ("qmsr-oracle report baselines --cache my.h5 --split val --out reports/", "another cache and split"),
    ),
    "report coverage": (
        ("qmsr-oracle report coverage", "Table 4 with the exact oracle"),
        ("qmsr-oracle report coverage --cache my.h5 --solvers exact,surrogate --out reports/",
         "exact and surrogate side by side, with the per-sample plot"),
    ),
    "report all": (
        ("qmsr-oracle report all --out reports/", "report.html, report.md, report.json and the figures"),
        ("qmsr-oracle report all --cache my.h5 --shapley-permutations 200 --out reports/",
         "sampled Shapley values, reproducible"),
        ("qmsr-oracle report all --removal runs/removal.json --coverage runs/coverage.json --out reports/",
         "reuse earlier removal and coverage runs"),
    ),
    "report router": (
        ("qmsr-oracle report router --cache medium.h5 --router router/", "Tables 1-2 of a trained router"),
        ("qmsr-oracle report router --cache medium-cd.h5 --router router/ --shared router-shared/ "
         "--analysis router-analysis/ --out reports/", "with the shared row and Table 3"),
    ),
    "verify": (
        ("qmsr-oracle verify --cache my.h5 --targets targets.h5", "re-score a targets file from the features"),
        ("qmsr-oracle verify --cache my.h5 --targets targets.h5 --quiet && echo ok", "answer by the exit status"),
    ),
    "analyze": (
        ("qmsr-oracle analyze removal --out runs/", "the removal curves, kept as runs/removal.json"),
        ("qmsr-oracle analyze shapley --help", "the options of one analysis"),
    ),
    "analyze removal": (
        ("qmsr-oracle analyze removal", "leave-one-out and the greedy curves on the built-in data"),
        ("qmsr-oracle analyze removal --cache my.h5 --experts SLURPP,UColor,PUGAN --json",
         "among three experts, one JSON object"),
    ),
    "analyze shapley": (
        ("qmsr-oracle analyze shapley --budget 600", "exact if it fits in 600 s, else sampled orders"),
        ("qmsr-oracle analyze shapley --method permutation --permutations 200 --json",
         "200 sampled orders, reproducible"),
    ),
    "analyze complementarity": (
        ("qmsr-oracle analyze complementarity --solver exact", "rescue events of the exact unrestricted targets"),
        ("qmsr-oracle analyze complementarity --cache my.h5 --targets targets.h5 --min-weight 0.1",
         "events of a targets file"),
    ),
    "analyze transfer": (
        ("qmsr-oracle analyze transfer --cache medium.h5 --router router-analysis/",
         "routing transfer of an analysis router (Table 3)"),
        ("qmsr-oracle analyze transfer --cache medium.h5 --router router-analysis/ --bootstrap 200 --json",
         "fewer bootstrap replicates, one JSON object"),
    ),
    "train": (
        ("qmsr-oracle train --cache my.h5 --targets targets.h5 --out router/", "the default (mask-wise) router"),
        ("qmsr-oracle train --cache my.h5 --targets targets-unrestricted.h5 --out router-analysis/ "
         "--variant analysis", "the analysis router for `analyze transfer`"),
    ),
    "evaluate": (
        ("qmsr-oracle evaluate --cache my.h5 --router router/", "Table 1 of the router on the test split"),
        ("qmsr-oracle evaluate --cache medium-cd.h5 --router router/ --by-category-split --json",
         "seen and unseen categories (Table 2)"),
    ),
}


def epilog(command: str) -> str | None:
    """The ``Examples:`` section of ``command`` (its words, ``""`` for the top level), or None."""
    lines = EXAMPLES.get(command)
    if not lines:
        return None
    out = ["Examples:"]
    for cmd, what in lines:
        out.append(f"  {cmd}")
        out.append(f"      {what}")
    return "\n".join(out)

