"""Safety: no unpickling of untrusted files anywhere in the package."""

from __future__ import annotations

import pathlib
import re

ROOT = pathlib.Path(__file__).resolve().parent.parent
FORBIDDEN = [r"\bimport pickle\b", r"\bpickle\.load", r"\btorch\.load\(", r"allow_pickle\s*=\s*True", r"\bjoblib\.load\(",
             r"\bdill\b", r"\bcloudpickle\b"]


def test_no_unpickling_in_the_package():
    hits = []
    for folder in ("qmsr_oracle", "solvers", "benchmarks"):
        for path in (ROOT / folder).rglob("*.py"):
            text = path.read_text()
            hits += [f"{path.relative_to(ROOT)}: {pat}" for pat in FORBIDDEN if re.search(pat, text)]
    assert hits == []


def test_the_check_would_see_a_torch_load():
    assert any(re.search(p, "w = torch.load(path)") for p in FORBIDDEN)
