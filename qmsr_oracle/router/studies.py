"""The router's studies that ``qmsr-oracle analyze`` runs: :data:`ROUTER_ANALYSES`.

Entries of the same shape as the action space's analyses
(:class:`qmsr_oracle.analyses.registry.Analysis`); the command line lists
them after :data:`qmsr_oracle.analyses.ANALYSES`. They are registered here,
on the router's side, because they study a trained router (the analyses of
the action space know nothing of the router). Importable without torch: the
runner loads the router only when it runs.

* ``transfer`` — routing transfer, paper Table 3 (:mod:`.transfer`).
"""

from __future__ import annotations

import time

from qmsr_oracle._util.jsonutil import clean_json
from qmsr_oracle.analyses.registry import Analysis, OptionKit, Session
from qmsr_oracle.reports.analyses import transfer_markdown
from qmsr_oracle.router.transfer import TRANSFER_VARIANTS, transfer_of_router

__all__ = ["ROUTER_ANALYSES"]


def _transfer_options(q, kit: OptionKit) -> None:
    q.add_argument("--cache", help="v1 feature cache (or its statistics file; the Raw features are read from the "
                   "cache it was reduced from) (default: the built-in `small` synthetic data in $QMSR_ORACLE_HOME)")
    q.add_argument("--router", required=True,
                   help=f"analysis router folder (`train --variant {TRANSFER_VARIANTS[0]}`)")
    q.add_argument("--split", default="test", choices=kit.splits,
                   help="samples to analyse (and to draw donor queries from)")
    q.add_argument("--bootstrap", type=kit.at_least(1, "the number of bootstrap replicates"), default=1000,
                   help="bootstrap replicates (images resampled)")
    q.add_argument("--seed", type=kit.seed, default=0, help="seed of the bootstrap's image draws")
    q.add_argument("--out", help="folder for transfer.json and transfer.md (default: none written)")
    q.add_argument("--json", action="store_true", help="print one JSON object on stdout instead of the table")
    q.add_argument("--quiet", action="store_true", help="no progress bars")


def _run_transfer(args, session: Session) -> dict:
    session.out_dir()
    src = session.input()
    t0 = time.perf_counter()
    res = transfer_of_router(src, args.router, split=args.split, n_boot=args.bootstrap, seed=args.seed,
                             progress=session.progress)
    data = res.as_json()
    data.update(split=args.split, router=str(args.router), cache=str(src), seconds=time.perf_counter() - t0)
    return clean_json(data)   # the Markdown is formatted from the JSON's values (NaN as null)


#: The router's studies, in ``analyze --help``'s order (after the action space's analyses).
ROUTER_ANALYSES: dict[str, Analysis] = {a.name: a for a in (
    Analysis("transfer", "routing transfer (paper Table 3): cross-mask and cross-query, rho, q or both",
             _transfer_options, _run_transfer, transfer_markdown,
             description="Routing transfer (paper Table 3). Targets: candidates with IoU strictly above their "
             "sample's median positive IoU. Each target's routing parameters (rho, q or both) are replaced by those "
             "of every other candidate of the sample (cross-mask) or of the same mask under every other query of "
             "the same image (cross-query); its features and the other candidates' scores stay. Reports the mean "
             "rank increase and the share of events leaving the top 10, with image-grouped bootstrap 95% "
             "intervals."),
)}
