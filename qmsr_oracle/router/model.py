"""The query-conditioned mask-wise router (paper Sec. III-B, Eq. 1-5).

Inputs per sample are only what a deployed router sees: the Raw features
:math:`R_c` of its C candidates, the text feature :math:`T` and a validity
mask over the padded candidate axis. Expert features are *not* inputs (paper
Fig. 2: "Enhanced features are excluded from router inputs"); they enter
only the score (:mod:`qmsr_oracle.router.scoring`).

.. math::

    h^{rel}_c &= f_{rel}([\\hat T - \\hat R_c;\\ \\hat T \\odot \\hat R_c;\\ s_c]),
    \\qquad s_{c,k} = \\cos(w_k \\odot \\hat T,\\ w_k \\odot \\hat R_c) \\quad (1, 2) \\\\
    h^{local}_c &= f_{local}([f_{state}(\\hat R_c);\\ \\sigma_c;\\ h^{rel}_c]) \\\\
    g &= [\\operatorname{mean}_{c\\ valid} h^{local}_c;\\ \\max_{c\\ valid} h^{local}_c],
    \\qquad h^{route}_c = f_{route}([h^{local}_c;\\ g]) \\quad (3) \\\\
    z_c &= z^{query}(\\hat T) + \\Delta z(h^{route}_c), \\quad p_c = \\operatorname{softmax}(z_c),
    \\quad \\rho_c = \\operatorname{sigmoid}(f_\\rho(h^{route}_c)) \\quad (4, 5)

The "Raw--text state" :math:`\\sigma_c` is the Raw retrieval score
:math:`\\cos(\\hat R_c, \\hat T)` and its offsets from the valid candidates'
maximum and mean (so the router knows where a candidate stands in the Raw
ranking; both are permutation-invariant over the candidate set). All
features are l2-normalised inside the module and scaled by
:math:`\\sqrt{D}` before the linear layers (unit-variance components).
Padding is zeroed on entry and excluded from the pooled context, so the
outputs of valid candidates do not depend on padding; the outputs at padded
positions are zero.

Variants (``RouterConfig.variant``, issue 11 §1; the registry
:data:`qmsr_oracle.router.variants.VARIANTS` and its behaviour flags; the same
parameters, so the same initialisation for a seed):

* ``mask`` (default): the mask-wise router above, hard Top-1 routing
  :math:`e_c = \\arg\\max_e p_{c,e}` at inference (Eq. 6-8).
* ``shared`` (``per_sample``): the image-query shared router (paper Table 1, "Image-Query
  Shared"): one routing state per sample from the pooled inputs,
  :math:`h^{route}_b = f_{route}([\\operatorname{mean}_c h^{local}_c;\\ g])`,
  so every candidate of a sample gets the same logits (one expert) and the
  same :math:`\\rho`.
* ``analysis`` (``soft``): the unrestricted analysis router (used by the transfer
  study): no Top-1; a soft expert preference :math:`q_c = p_c` and
  :math:`\\rho_c` per candidate, scored as
  :math:`S_c = \\cos((1 - \\rho_c) \\hat R_c + \\rho_c \\sum_e q_{c,e} \\hat E_{c,e},\\ \\hat T)`.

:meth:`Router.routing` gives every variant's per-candidate routing
:math:`(q, \\rho)` (the one-hot of the chosen expert for ``mask`` and
``shared``), from which :func:`qmsr_oracle.router.scoring.fused_scores`
computes the scores.
"""

from __future__ import annotations

import contextlib

import math
from dataclasses import asdict, dataclass
from typing import NamedTuple

import torch
from torch import nn

from qmsr_oracle.router.scoring import ste_onehot
from qmsr_oracle.router.variants import DEFAULT_VARIANT, VARIANTS, get_variant

__all__ = ["Router", "RouterConfig", "RouterOutput", "one_thread"]


@dataclass(frozen=True)
class RouterConfig:
    """Architecture of a :class:`Router` (written to the JSON config).

    Attributes
    ----------
    dim : int
        Feature dimension D.
    experts : tuple of str
        The experts the router chooses among (its K outputs, in this order).
    hidden : int
        Hidden size (256 in the paper).
    perspectives : int
        Number P of learned perspective vectors :math:`w_k` (Eq. 2).
    variant : str
        A name of :data:`~qmsr_oracle.router.variants.VARIANTS`; see the module docstring.
    """

    dim: int
    experts: tuple[str, ...]
    hidden: int = 256
    perspectives: int = 16
    variant: str = DEFAULT_VARIANT

    def __post_init__(self):
        for name in ("dim", "hidden", "perspectives"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"`{name}` must be a positive integer; found {v!r}")
        get_variant(self.variant)  # ValueError naming the choices
        if len(self.experts) < 1:
            raise ValueError("`experts` must name at least one expert")
        object.__setattr__(self, "experts", tuple(str(e) for e in self.experts))

    def as_dict(self) -> dict:
        d = asdict(self)
        d["experts"] = list(self.experts)
        return d

    @property
    def behaviour(self):
        """The variant's registry entry (:class:`~qmsr_oracle.router.variants.Variant`: its behaviour flags)."""
        return VARIANTS[self.variant]


class RouterOutput(NamedTuple):
    """Outputs of :meth:`Router.forward` (zeros at padded candidates).

    z : [B, C, K] logits (Eq. 4); p : [B, C, K] softmax(z); rho : [B, C] strength
    (Eq. 5); z_query : [B, K] query prior; dz : [B, C, K] mask-specific correction.
    """

    z: torch.Tensor
    p: torch.Tensor
    rho: torch.Tensor
    z_query: torch.Tensor
    dz: torch.Tensor


def _mlp(n_in, hidden, n_out):
    return nn.Sequential(nn.Linear(n_in, hidden), nn.GELU(), nn.Linear(hidden, n_out))


def _unit(x):
    return x / torch.linalg.vector_norm(x, dim=-1, keepdim=True).clamp_min(torch.finfo(x.dtype).tiny)


def masked_mean_max(h, mask):
    """Masked mean and max over the candidate axis of ``h`` [B, C, H]: [B, 2H].

    Rows without a valid candidate get zeros. Order-independent over the
    valid candidates (a sum and a max), so the context is permutation-invariant.
    """
    m = mask[..., None]
    count = mask.sum(dim=1, keepdim=True).clamp_min(1).to(h.dtype)
    mean = torch.where(m, h, torch.zeros_like(h)).sum(dim=1) / count
    mx = torch.where(m, h, torch.full_like(h, -math.inf)).amax(dim=1) if h.shape[1] else h.new_zeros(h.shape[0], h.shape[2])
    mx = torch.where(mask.any(dim=1, keepdim=True), mx, torch.zeros_like(mx))
    return torch.cat([mean, mx], dim=-1)


class Router(nn.Module):
    """The QMSR student router (paper Eq. 1-5); see the module docstring.

    Parameters
    ----------
    config : RouterConfig

    Examples
    --------
    >>> import torch
    >>> _ = torch.manual_seed(0)
    >>> r = Router(RouterConfig(dim=8, experts=("A", "B", "C"), hidden=16, perspectives=4))
    >>> out = r(torch.randn(2, 5, 8), torch.randn(2, 8), torch.tensor([[1, 1, 1, 0, 0], [1] * 5], dtype=torch.bool))
    >>> tuple(out.p.shape), tuple(out.rho.shape), float(out.rho[0, 3].detach())
    ((2, 5, 3), (2, 5), 0.0)
    """

    def __init__(self, config: RouterConfig):
        super().__init__()
        if not isinstance(config, RouterConfig):
            raise TypeError(f"`config` must be a RouterConfig; found {type(config).__name__}")
        self.config = config
        D, H, P, K = config.dim, config.hidden, config.perspectives, len(config.experts)
        # perspective vectors w_k (Eq. 2), initialised near all-ones (plain cosine)
        self.perspective = nn.Parameter(1.0 + 0.1 * torch.randn(P, D))
        self.f_rel = _mlp(2 * D + P, H, H)
        self.f_state = nn.Linear(D, H)
        self.f_local = _mlp(2 * H + 3, H, H)
        self.f_route = nn.Sequential(_mlp(3 * H, H, H), nn.GELU())
        self.f_dz = nn.Linear(H, K)
        self.f_rho = nn.Linear(H, 1)
        self.f_query = _mlp(D, H, K)

    def forward(self, raw, text, mask) -> RouterOutput:
        """Route the candidates of a batch.

        Parameters
        ----------
        raw : Tensor [B, C, D]
            Raw candidate features (any scale; padding may hold anything finite or not).
        text : Tensor [B, D]
            Text features.
        mask : Tensor [B, C] bool
            Valid candidates.
        """
        raw, text, mask = _forward_iv(raw, text, mask, self.config.dim)
        dtype = self.f_state.weight.dtype
        B, C = mask.shape
        D, H = self.config.dim, self.config.hidden
        scale = math.sqrt(D)
        # per-candidate work on the valid rows only (padding never enters)
        b_of, c_of = torch.nonzero(mask, as_tuple=True)
        xr = _unit(raw[b_of, c_of].to(dtype)) * scale                        # [N, D]
        xt_s = _unit(text.to(dtype)) * scale                                 # [B, D]
        xt = xt_s[b_of]
        prod = xt * xr
        # multi-perspective cosines (Eq. 2)
        w2 = self.perspective.square()
        s = (prod @ w2.T) / torch.sqrt((xt_s.square() @ w2.T)[b_of] * (xr.square() @ w2.T)).clamp_min(torch.finfo(dtype).tiny)
        # f_rel's first layer on [T - R; T * R; s] (Eq. 1), split by blocks of its input
        lin = self.f_rel[0]
        w_d, w_p, w_s = lin.weight[:, :D], lin.weight[:, D:2 * D], lin.weight[:, 2 * D:]
        pre = (xt_s @ w_d.T)[b_of] - xr @ w_d.T + prod @ w_p.T + s @ w_s.T + lin.bias
        h_rel = self.f_rel[2](self.f_rel[1](pre))
        # Raw-text state: the Raw score and its place in the candidate set
        s0 = (prod.sum(dim=-1) / D)
        s0_pad = _pad(s0[:, None], b_of, c_of, B, C)[..., 0]
        ctx0 = masked_mean_max(s0_pad[..., None], mask)[b_of]                # [N, 2]
        state = torch.stack([s0, s0 - ctx0[:, 0], s0 - ctx0[:, 1]], dim=-1) * 10.0
        h_local = self.f_local(torch.cat([self.f_state(xr), state, h_rel], dim=-1))
        g = masked_mean_max(_pad(h_local, b_of, c_of, B, C), mask)            # permutation-invariant
        if self.config.behaviour.per_sample:
            # one routing state per sample, from the pooled candidates (mean of h_local, then g)
            h_route = self.f_route(torch.cat([g[:, :H], g], dim=-1))[b_of]
        else:
            h_route = self.f_route(torch.cat([h_local, g[b_of]], dim=-1))     # Eq. 3
        z_query = self.f_query(xt_s)
        dz_v = self.f_dz(h_route)
        z_v = z_query[b_of] + dz_v                                            # Eq. 4
        rho_v = torch.sigmoid(self.f_rho(h_route)).squeeze(-1)                # Eq. 5
        return RouterOutput(z=_pad(z_v, b_of, c_of, B, C), p=_pad(torch.softmax(z_v, dim=-1), b_of, c_of, B, C),
                            rho=_pad(rho_v[:, None], b_of, c_of, B, C)[..., 0], z_query=z_query,
                            dz=_pad(dz_v, b_of, c_of, B, C))

    def mixing(self, out: RouterOutput) -> torch.Tensor:
        """Training-time expert mix of the main ranking branch [B, C, K].

        Hard variants (``mask``, ``shared``): the straight-through Top-1 vector
        (Eq. 12, forward one-hot, backward through p); ``soft`` ones (``analysis``):
        p itself (no Top-1).
        """
        return out.p if self.config.behaviour.soft else ste_onehot(out.p)

    @torch.no_grad()
    def routing(self, batch, *, tau_rho=None) -> tuple[torch.Tensor, torch.Tensor]:
        """Per-candidate routing ``(q, rho)`` of any variant, as evaluated.

        Parameters
        ----------
        batch : dict
            With ``raw`` [B, C, D], ``text`` [B, D] and ``mask`` [B, C] bool
            (as :func:`qmsr_oracle.router.data.batch` makes; other keys ignored).
        tau_rho : float, optional
            Raw fallback: ``rho`` below it is set to 0. Default: the trained
            router's calibrated ``meta["tau_rho"]`` (0, no fallback, for a
            router without ``meta``). Pass 0.0 for the raw strengths.

        Returns
        -------
        q : Tensor [B, C, K]
            Expert preference on the simplex: the one-hot of the chosen
            expert (``mask``, ``shared``) or the soft ``p_c`` (``analysis``);
            zeros at padded candidates.
        rho : Tensor [B, C]
            Strength in [0, 1] after the fallback; zeros at padding. The
            score of candidate c is ``fused_scores(G, a, rho, q)`` (Eq. 8).
        """
        if tau_rho is None:
            tau_rho = float(getattr(self, "meta", {}).get("tau_rho", 0.0))
        out = self(batch["raw"], batch["text"], batch["mask"])
        mask = batch["mask"]
        if self.config.behaviour.soft:
            q = out.p
        else:
            q = torch.nn.functional.one_hot(out.p.argmax(dim=-1), out.p.shape[-1]).to(out.p.dtype)
            q = torch.where(mask[..., None], q, torch.zeros_like(q))
        rho = torch.where(out.rho < tau_rho, torch.zeros_like(out.rho), out.rho)
        return q, rho



@contextlib.contextmanager
def one_thread():
    """Run torch's CPU kernels on one thread inside the block (the previous count restored after).

    Torch splits a reduction (a matmul, a sum) across its intra-op threads,
    and the split changes the rounding: with its default thread count,
    training with one seed gave other weights on another run (issue 19 §3).
    ``train`` and ``evaluate`` run inside this block, so their numbers do not
    depend on the machine's cores or on ``OMP_NUM_THREADS``.
    """
    prev = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(prev)


def _pad(v, b_of, c_of, B, C):
    """Scatter valid rows [N, F] into a zero-padded [B, C, F]."""
    out = v.new_zeros(B, C, v.shape[-1])
    return out.index_put((b_of, c_of), v)


def _forward_iv(raw, text, mask, dim):
    for name, x in (("raw", raw), ("text", text), ("mask", mask)):
        if not isinstance(x, torch.Tensor):
            raise TypeError(f"`{name}` must be a torch.Tensor; found {type(x).__name__}")
    if raw.ndim != 3 or raw.shape[2] != dim:
        raise ValueError(f"`raw` must have shape [B, C, {dim}]; found {tuple(raw.shape)}")
    if text.shape != (raw.shape[0], dim):
        raise ValueError(f"`text` must have shape [{raw.shape[0]}, {dim}]; found {tuple(text.shape)}")
    if mask.shape != raw.shape[:2]:
        raise ValueError(f"`mask` must have shape {tuple(raw.shape[:2])}; found {tuple(mask.shape)}")
    if mask.dtype != torch.bool:
        raise TypeError(f"`mask` must be a bool tensor; found dtype {mask.dtype}")
    return raw, text, mask
