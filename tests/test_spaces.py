"""The action-space registry: parsing, subsets, errors from the registry."""

from __future__ import annotations

import re

import numpy as np
import pytest

from qmsr_oracle.spaces import SPACES, parse_space, space_names

EXPERTS = ("FUnIE-GAN", "UColor", "SLURPP")


@pytest.mark.parametrize("name, kind, allowed", [
    ("raw", "fixed", ()),
    ("uniform", "fixed", EXPERTS),
    ("fixed:UColor", "fixed", ("UColor",)),
    ("single", "single", EXPERTS),
    ("unrestricted", "unrestricted", EXPERTS),
])
def test_every_registered_space_parses(name, kind, allowed):
    s = parse_space(name, EXPERTS)
    assert s.kind == kind and s.allowed == allowed
    if kind == "fixed":
        lam = s.fixed_lam
        assert lam.shape == (4,) and lam.sum() == pytest.approx(1.0) and np.all(lam >= 0)


def test_registry_is_the_single_source_of_names():
    assert sorted(SPACES) == ["fixed", "raw", "single", "uniform", "unrestricted"]
    assert space_names() == ["fixed:NAME", "raw", "single", "uniform", "unrestricted"]
    with pytest.raises(ValueError, match=re.escape("choose one of fixed:NAME, raw, single, uniform, unrestricted")):
        parse_space("oracle", EXPERTS)


def test_subsets_keep_cache_order_and_uniform_weights_them_equally():
    s = parse_space("uniform", EXPERTS, experts="SLURPP,FUnIE-GAN")
    assert s.allowed == ("FUnIE-GAN", "SLURPP")
    np.testing.assert_allclose(s.fixed_lam, [0, 0.5, 0, 0.5])
    assert parse_space("unrestricted", EXPERTS, experts=["UColor"]).vertex_mask.tolist() == [True, False, True, False]


@pytest.mark.parametrize("name, experts, message", [
    ("fixed", None, "`--space`: `fixed` needs an expert name, as in `fixed:FUnIE-GAN`"),
    ("fixed:WF-Diff", None, "`--space`: unknown expert `WF-Diff` in `fixed:WF-Diff`"),
    ("single:UColor", None, "`--space`: `single` takes no `:argument`; found `single:UColor`"),
    ("single", "UColor,PUGAN", "`--experts`: unknown expert `PUGAN`"),
    ("uniform", [], "`--experts`: the `uniform` space needs at least one expert; found none"),
])
def test_bad_spaces_name_the_argument(name, experts, message):
    with pytest.raises(ValueError, match=re.escape(message)):
        parse_space(name, EXPERTS, experts=experts)
