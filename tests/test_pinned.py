"""What the analyses and the router's loss compute, pinned by hand (issue 23).

* Shapley permutation intervals at 2-5 orders: the mean, the sample
  standard deviation (``ddof=1``) and the Student-t quantile with ``m - 1``
  degrees of freedom (tabulated values below, never 1.96), computed by hand
  for a game with an interaction.
* Removal and addition curves with constructed ties: the earlier expert in
  cache order goes (or comes) first.
* Complementarity's four NDCG values, and above all *without*, recomputed
  here from the features of a hand-made sample.
* Every loss term of Eq. 16 is present in the total with its lambda
  (removing any one changes the total by exactly lambda times the term).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from qmsr_oracle.analyses.complementarity import rescue_events
from qmsr_oracle.analyses.removal import removal_curves
from qmsr_oracle.analyses.shapley import shapley_permutation

#: Student t quantiles t_{0.975, df} (tables), df = 1..4.
T975 = {1: 12.706204736174698, 2: 4.302652729749464, 3: 3.182446305284263, 4: 2.7764451051977934}

W = np.array([0.1, 0.25, 0.4])


def game(mask: int) -> float:
    """Additive values W plus 1.0 when players 0 and 1 are both in."""
    members = [i for i in range(3) if mask >> i & 1]
    return float(sum(W[i] for i in members) + (1.0 if {0, 1} <= set(members) else 0.0))


@pytest.mark.parametrize("m", [2, 3, 4, 5])
def test_shapley_intervals_at_few_orders_by_hand(m):
    est = shapley_permutation(3, game, n_permutations=m, rng=7)
    gen = np.random.default_rng(7)  # the documented stream: the orders are its first permutations
    orders = [gen.permutation(3) for _ in range(m)]
    contrib = np.zeros((m, 3))
    for r, order in enumerate(orders):
        seen = set()
        for i in order:
            i = int(i)
            bonus = 1.0 if i in (0, 1) and (1 - i) in seen else 0.0
            contrib[r, i] = W[i] + bonus
            seen.add(i)
    mean = contrib.sum(axis=0) / m
    sd = np.sqrt(((contrib - mean) ** 2).sum(axis=0) / (m - 1))
    half = T975[m - 1] * sd / math.sqrt(m)
    assert est.n_permutations == m
    assert np.allclose(est.values, mean, rtol=0, atol=1e-15)
    assert np.allclose(est.ci[:, 0], mean - half, rtol=0, atol=1e-12)
    assert np.allclose(est.ci[:, 1], mean + half, rtol=0, atol=1e-12)
    assert half[0] > 0  # the orders disagree on player 0: a real interval, not a point


class _Game:
    """A subset game given by a table of values (``mask -> v``)."""

    space = "unrestricted"

    def __init__(self, players, table):
        self.players, self.K, self._t = tuple(players), len(players), table
        self.v_all, self.v_raw = table[(1 << len(players)) - 1], table[0]

    def value(self, mask):
        return self._t[mask]

    def n_bounded(self, mask):
        return 0  # every value of the table is exact

    def counts(self):
        return {}


def test_removal_and_addition_break_ties_to_the_earlier_expert():
    # three experts; every removal from the full set costs the same, and so on down: all ties
    table = {m: float(bin(m).count("1")) for m in range(8)}
    curves = removal_curves(_Game(["A", "B", "C"], table))
    assert [name for name, _ in curves.backward] == ["A", "B", "C"]
    assert [name for name, _ in curves.forward] == ["A", "B", "C"]
    assert [v for _, v in curves.backward] == [2.0, 1.0, 0.0]
    # a tie between B and C only (A is worth keeping): B goes first, then C
    table = {0: 0.0, 1: 0.9, 2: 0.1, 4: 0.1, 3: 0.95, 5: 0.95, 6: 0.2, 7: 1.0}
    curves = removal_curves(_Game(["A", "B", "C"], table))
    assert [name for name, _ in curves.backward] == ["B", "C", "A"]
    assert curves.leave_one_out == {"A": 0.2, "B": 0.95, "C": 0.95}


def _unit(x):
    return x / np.linalg.norm(x, axis=-1, keepdims=True)


def _ndcg10(scores, iou):
    order = np.argsort(-scores, kind="stable")
    disc = 1.0 / np.log2(np.arange(2, 2 + scores.size))
    ideal = np.sort(iou)[::-1]
    return float(np.sum(iou[order][:10] * disc[:10]) / np.sum(ideal[:10] * disc[:10]))


def test_complementarity_values_recomputed_from_the_features():
    rng = np.random.default_rng(4)
    n, K, D = 6, 3, 8
    V = _unit(rng.standard_normal((n, K + 1, D)))  # per candidate: Raw and the experts' unit features
    t = _unit(rng.standard_normal(D))
    G = np.einsum("nid,njd->nij", V, V)
    a = V @ t
    iou = np.array([0.9, 0.0, 0.5, 0.0, 0.2, 0.7])
    weights = np.array([[0.3, 0.4, 0.0], [0.0, 0.6, 0.2], [0.5, 0.0, 0.5], [0.1, 0.1, 0.1], [0.0, 0.0, 0.9],
                        [0.2, 0.2, 0.2]])
    offsets = np.array([0, n])
    ev = rescue_events(G, a, iou, offsets, weights, min_weight=0.05)

    def score(c, lam):
        f = lam @ V[c]
        return float(f @ t / np.linalg.norm(f))

    full_scores = np.array([score(c, np.concatenate([[1 - weights[c].sum()], weights[c]])) for c in range(n)])
    expected = []
    for c in range(n):
        for e in range(K):
            w = weights[c, e]
            if w < 0.05:
                continue
            lam = np.concatenate([[1 - weights[c].sum()], weights[c]])
            without = lam.copy()
            without[0] += w
            without[e + 1] = 0.0
            alone = np.zeros(K + 1)
            alone[0], alone[e + 1] = 1 - w, w
            vals = []
            for new in (None, score(c, np.eye(K + 1)[0]), score(c, alone), score(c, without)):
                s = full_scores.copy()
                if new is not None:
                    s[c] = new
                vals.append(_ndcg10(s, iou))
            expected.append((c, e, *vals))
    assert [(int(p), int(x)) for p, x in zip(ev.pair, ev.expert)] == [(c, e) for c, e, *_ in expected]
    got = np.stack([ev.full, ev.base, ev.alone, ev.without], axis=1)
    want = np.array([v for *_, f, b, al, wo in expected for v in (f, b, al, wo)]).reshape(-1, 4)
    assert np.allclose(got, want, rtol=0, atol=1e-12)
    # the "without" values are not all the full ones: this sample exercises the path
    assert np.any(np.abs(want[:, 3] - want[:, 0]) > 1e-6)
    assert np.array_equal(ev.rescued, (want[:, 2] < want[:, 1] - 1e-9) & (want[:, 3] < want[:, 0] - 1e-9))


def test_every_loss_term_is_in_the_total_with_its_lambda(tmp_path):
    torch = pytest.importorskip("torch")
    from qmsr_oracle import synth
    from qmsr_oracle.router import Router, RouterConfig
    from qmsr_oracle.router.train import _soft_state, step_losses
    from tests.test_router_variants import FAST, _cfg, _first_batch
    from qmsr_oracle.oracle import distillation_targets
    from qmsr_oracle.targets import write_targets
    from tests.test_router_train import PRESET

    cache = synth.generate(PRESET, seed=0, out=tmp_path / "cache.h5")
    targets = write_targets(distillation_targets(cache, space="single", split="train"), tmp_path / "train.h5")
    b = _first_batch(cache, targets)
    cfg = _cfg()
    w, tau = _soft_state(0, 100, cfg)
    assert w > 0

    def total(lambdas):
        torch.manual_seed(0)
        r = Router(RouterConfig(dim=32, experts=tuple(synth.EXPERTS), **FAST))
        loss, terms = step_losses(r, b, dataclasses.replace(cfg, lambdas=lambdas), w, tau)
        return float(loss.detach()), terms

    base, terms = total(cfg.lambdas)
    names = {"hard": "rank_hard", "soft": "rank_soft", "distill": "distill", "rho": "rho", "prior": "prior",
             "center": "center"}
    assert sorted(terms) == sorted(names.values())
    for field_name, term in names.items():
        lam = getattr(cfg.lambdas, field_name)
        assert lam > 0 and terms[term] != 0.0, (field_name, terms[term])
        dropped, _ = total(dataclasses.replace(cfg.lambdas, **{field_name: 0.0}))
        factor = w if field_name == "soft" else 1.0
        # the total is float32: a few units of its last place
        assert base - dropped == pytest.approx(lam * factor * terms[term], rel=1e-3, abs=1e-5 * max(1.0, abs(base))), \
            field_name


def test_oracle_gain_share_by_hand():
    from qmsr_oracle.router.evaluate import oracle_gain_share

    assert oracle_gain_share(0.6, 0.4, 0.8) == pytest.approx(0.5, abs=1e-15)  # (0.6 - 0.4) / (0.8 - 0.4)
    assert oracle_gain_share(0.3, 0.4, 0.6) == pytest.approx(-0.5, abs=1e-15)  # worse than Raw: negative
    assert math.isnan(oracle_gain_share(0.5, 0.4, 0.4))  # the oracle gains nothing: no share
