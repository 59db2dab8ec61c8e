"""Reports: Markdown, JSON, PNG and one HTML page, each written from a JSON object.

* :mod:`.tables` — Table 1 baselines (:func:`baselines_report`) and Table 4
  gain coverage (:func:`coverage_report`): ``report baselines|coverage``;
* :mod:`.analyses` — the Markdown of ``analyze NAME`` (removal, shapley,
  complementarity, transfer's Table 3);
* :mod:`.full` — ``report all``, one self-contained page (:func:`full_report`);
* :mod:`.router` — ``report router`` (:func:`router_report`);
* :mod:`._render` — what they share: number formats, tables, figures and the
  atomic writes.

The names are loaded on first use (PEP 562): the formatting modules, which
the command line's analyses registry refers to, import neither h5py nor
matplotlib nor torch.
"""

from qmsr_oracle._util.lazy import lazy_exports

_EXPORTS = {
    "qmsr_oracle.reports.tables": ("baselines_report", "coverage_report", "gain_coverage", "solvers_iv",
                                   "COVERAGE_DEFINITION"),
    "qmsr_oracle.reports.analyses": ("removal_markdown", "shapley_markdown", "complementarity_markdown",
                                     "table3_markdown", "transfer_markdown", "write_analysis"),
    "qmsr_oracle.reports.full": ("full_report",),
    "qmsr_oracle.reports.router": ("router_report", "router_report_data", "router_markdown"),
}
__all__, __getattr__, __dir__ = lazy_exports(__name__, _EXPORTS, globals())
