"""The router variants, in one registry (issue 11 §1); importable without torch.

Every variant has the same parameters (so the same initialisation for a
seed, :class:`qmsr_oracle.router.model.Router`); they differ in two
behaviours, which the model, training, evaluation, the reports and the
transfer study read from here instead of comparing names:

* ``per_sample``: one routing state per sample (image-query) from the pooled
  candidates, so every candidate of a sample gets the same expert and the
  same :math:`\\rho` (paper Table 1, "Image-Query Shared");
* ``soft``: the expert preference is the soft :math:`q_c = p_c` (training's
  main branch mixes the experts by it, and so do the evaluated scores; no
  Top-1); otherwise the hard Top-1 :math:`e_c = \\arg\\max_e p_{c,e}`
  (Eq. 6-8), straight-through in training (Eq. 12).

``report_option`` is the ``report router`` option that takes a router of
this variant for its own piece of the report (``--shared``: Table 1's
shared row; ``--analysis``: Table 3); ``None`` for the router of Table 1
itself, which may be of any variant.

The ``train --variant`` choices, its help and every "unknown variant"
message come from :data:`VARIANTS` (in its order; :data:`DEFAULT_VARIANT`
first). A new variant is one entry here plus what its flags do not cover.

>>> [(v.name, v.per_sample, v.soft) for v in VARIANTS.values()]
[('mask', False, False), ('shared', True, False), ('analysis', False, True)]
>>> get_variant("shared").report_option
'--shared'
"""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["Variant", "VARIANTS", "DEFAULT_VARIANT", "get_variant", "variant_of_option"]


@dataclass(frozen=True)
class Variant:
    """One router variant (see the module docstring).

    Attributes
    ----------
    name : str
        As in ``train --variant``, ``RouterConfig.variant`` and the router's ``config.json``.
    per_sample : bool
        One routing decision (expert and :math:`\\rho`) per image-query sample.
    soft : bool
        Evaluated (and trained) with its soft expert preference, not the argmax's one-hot.
    help : str
        Its description in ``train --help``.
    report_option : str or None
        The ``report router`` option that needs a router of this variant.
    """

    name: str
    per_sample: bool
    soft: bool
    help: str
    report_option: str | None = None


VARIANTS: dict[str, Variant] = {v.name: v for v in (
    Variant("mask", per_sample=False, soft=False, help="mask-wise, hard Top-1; the default"),
    Variant("shared", per_sample=True, soft=False,
            help="image-query shared: one expert and one rho per sample, paper Table 1 \"Image-Query Shared\"",
            report_option="--shared"),
    Variant("analysis", per_sample=False, soft=True,
            help="unrestricted: soft expert preference q_c and rho_c per candidate, no Top-1",
            report_option="--analysis"),
)}

#: The variant of ``train`` without ``--variant``, and of a router folder written before the variants existed.
DEFAULT_VARIANT = "mask"


def get_variant(name) -> Variant:
    """The registry entry of ``name``; ``ValueError`` (naming ``--variant`` and the choices) for an unknown one.

    >>> get_variant("bogus")
    Traceback (most recent call last):
    ...
    ValueError: `--variant` must be one of mask, shared, analysis; found `bogus`
    """
    try:
        return VARIANTS[name]
    except (KeyError, TypeError):
        raise ValueError(f"`--variant` must be one of {', '.join(VARIANTS)}; found `{name}`") from None


def variant_of_option(option: str) -> Variant:
    """The variant that ``report router``'s ``option`` (``--shared``, ``--analysis``) needs.

    >>> variant_of_option("--analysis").name
    'analysis'
    """
    return next(v for v in VARIANTS.values() if v.report_option == option)
