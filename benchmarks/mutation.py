"""A scripted mutation pass (issue 23): hand-made mutants of the code the tests must guard, and who kills them.

Each mutant replaces one exact snippet of one file (it must occur exactly
once) in a scratch copy of the committed tree (``git archive HEAD``), and
runs the tests named for its area (``pytest -x``): the mutant is *killed*
when they fail, *survives* when they pass, and *timeout* when they run past
the limit (counted apart). A mutant marked ``equivalent`` changes no
behaviour the contract states; it is run and reported but left out of the
score. The score is killed / (non-equivalent mutants).

    python -m benchmarks.mutation --out benchmarks/results/mutation.json   # all (about 20-40 min on 2 loaded cores)
    python -m benchmarks.mutation --only cert,journal                      # some areas
    python -m benchmarks.mutation --list                                   # the mutants, without running

The latest report is in ``docs/testing.md`` (its table comes from the JSON).
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import subprocess
import sys
import tempfile
import time

ROOT = pathlib.Path(__file__).resolve().parent.parent

#: The tests each area runs against its mutants.
TESTS = {
    "cert": ["tests/test_golden.py", "tests/test_oracle.py"],
    "realise": ["tests/test_tolerances.py", "tests/test_realise.py", "tests/test_golden.py"],
    "topk": ["tests/test_golden.py", "tests/test_exact_ranking.py", "tests/test_ties.py"],
    "journal": ["tests/test_contracts.py", "tests/test_journal.py"],
    "analyses": ["tests/test_pinned.py", "tests/test_analyses.py"],
    "router": ["tests/test_router.py", "tests/test_pinned.py"],
    "numerics": ["tests/test_tolerances.py", "tests/test_golden.py", "tests/test_exact_dots.py"],
}

# (id, area, file, old, new, note); note "equivalent: why" marks an equivalent mutant
MUTANTS = [
    # -- certification
    ("cert-tol-10x", "cert", "qmsr_oracle/oracle/_result.py", "CERTIFY_TOL = 1e-12", "CERTIFY_TOL = 1e-11", ""),
    ("cert-tol-tenth", "cert", "qmsr_oracle/oracle/_result.py", "CERTIFY_TOL = 1e-12", "CERTIFY_TOL = 1e-13", ""),
    ("cert-skip-check", "cert", "qmsr_oracle/oracle/_exact.py",
     "certified = scored & solved & (realised >= bound - CERTIFY_TOL)", "certified = scored & solved", ""),
    ("cert-no-tol", "cert", "qmsr_oracle/oracle/_exact.py",
     "(realised >= bound - CERTIFY_TOL)", "(realised >= bound)", ""),
    ("cert-unsolved", "cert", "qmsr_oracle/oracle/_exact.py",
     "certified = scored & solved & (", "certified = scored & (", ""),
    ("cert-gap-sign", "cert", "qmsr_oracle/oracle/_result.py",
     "return np.where(self.certified, 0.0, self.bound - self.ndcg)",
     "return np.where(self.certified, 0.0, self.ndcg - self.bound)", ""),
    ("cert-bounded-count", "cert", "qmsr_oracle/oracle/_result.py",
     "return int(np.sum(np.isfinite(self.ndcg) & ~self.certified))", "return int(np.sum(~self.certified))", ""),
    ("cert-weights-clip", "cert", "qmsr_oracle/oracle/_exact.py",
     "weights[weights < 0] = 0.0", "weights[weights < -1.0] = 0.0", ""),
    # -- realisation
    ("real-tol-10x", "realise", "solvers/realise.py",
     "def hit_points(G, a, lam_from, lam_to, target, *, max_iter=200, tol=1e-13,",
     "def hit_points(G, a, lam_from, lam_to, target, *, max_iter=200, tol=1e-12,", ""),
    ("real-tol-10x-scores", "realise", "solvers/realise.py",
     "def hit_scores(G, a, lam_from, lam_to, target, *, max_iter=200, tol=1e-13,",
     "def hit_scores(G, a, lam_from, lam_to, target, *, max_iter=200, tol=1e-12,", ""),
    ("real-endpoint-window", "realise", "solvers/realise.py",
     "lo = np.minimum(s_from, s_to) - tol", "lo = np.minimum(s_from, s_to) - 10 * tol", ""),
    ("real-at-from", "realise", "solvers/realise.py",
     "at_from = np.abs(s_from - target) <= tol", "at_from = np.abs(s_from - target) < 0.0", ""),
    ("real-closer", "realise", "solvers/realise.py", "closer = err < cur_err", "closer = err > cur_err", ""),
    ("real-sign", "realise", "solvers/realise.py",
     "sign = np.where(s_to[rows] >= s_from[rows], 1.0, -1.0)",
     "sign = np.where(s_to[rows] >= s_from[rows], 1.0, 1.0)", ""),
    ("real-max-iter", "realise", "solvers/realise.py",
     "def hit_points(G, a, lam_from, lam_to, target, *, max_iter=200,",
     "def hit_points(G, a, lam_from, lam_to, target, *, max_iter=20,", ""),
    # -- top-k search (shared Python code; the compiled twins are guarded by their own tests)
    ("topk-shrink-same", "topk", "solvers/topk/search.py",
     "if dcg(gain, lower) >= ub - _SAME:", "if dcg(gain, lower) >= ub - 1e-6:", ""),
    ("topk-memo", "topk", "solvers/topk/search.py",
     "if here is not None and here > val + _SAME:", "if here is not None and here > val - 0.5:", ""),
    ("topk-prune", "topk", "solvers/topk/bounds.py",
     "return b <= best_val or _bound(", "return b < best_val - 0.5 or _bound(", ""),
    ("topk-best", "topk", "solvers/topk/search.py", "if val > best_val:", "if val < best_val:", ""),
    # -- journal, lock, outputs
    ("jour-no-spaces", "journal", "qmsr_oracle/oracle/_chunked.py",
     "spaces=[sp.label for sp in spaces], k=int(k)", "k=int(k)", ""),
    ("jour-no-seed", "journal", "qmsr_oracle/oracle/_chunked.py", "k=int(k), rng=rng,", "k=int(k),", ""),
    ("jour-no-version", "journal", "qmsr_oracle/execution/journal.py",
     'extra["version"] = self.version', "pass", ""),
    ("jour-compare-pid", "journal", "qmsr_oracle/execution/journal.py",
     'UNCOMPARED = ("writer_pid",)', "UNCOMPARED = ()", ""),
    ("jour-no-lock", "journal", "qmsr_oracle/execution/journal.py",
     "self.lock = lock_output(self.out, command=command, notice=False)",
     "self.lock = None", ""),
    ("jour-no-takeover-notice", "journal", "qmsr_oracle/_util/lock.py",
     "return self.previous is not None and self.previous != self.pid and not pid_alive(self.previous)",
     "return False", ""),
    ("jour-keep-empty", "journal", "qmsr_oracle/execution/journal.py",
     "        if n == 0:\n            j.remove()\n            continue\n", "", ""),
    ("jour-folder-rule", "journal", "qmsr_oracle/_util/atomic.py",
     "if not parents and not out.exists() and not out.parent.exists():", "if False:", ""),
    ("jour-no-replace-notice", "journal", "qmsr_oracle/_util/atomic.py",
     "if existed and _REPLACE_NOTICE[\"prefix\"] is not None:", "if False:", ""),
    ("jour-no-watchdog", "journal", "qmsr_oracle/execution/_loky.py",
     "    if parent is not None:\n        watch_parent(parent)\n", "", ""),
    ("jour-unreadable-trusted", "journal", "qmsr_oracle/execution/journal.py",
     "        except (OSError, EOFError, ValueError, KeyError):\n            return None",
     "        except (OSError, EOFError, ValueError, KeyError):\n            return {}", ""),
    # -- analyses
    ("ana-t-1.96", "analyses", "qmsr_oracle/analyses/shapley.py",
     "q = float(student_t.ppf(0.5 + _LEVEL / 2, len(rows) - 1))", "q = 1.96", ""),
    ("ana-ddof0", "analyses", "qmsr_oracle/analyses/shapley.py", "c.std(axis=0, ddof=1)", "c.std(axis=0, ddof=0)", ""),
    ("ana-dof", "analyses", "qmsr_oracle/analyses/shapley.py", "_LEVEL / 2, len(rows) - 1))",
     "_LEVEL / 2, len(rows)))", ""),
    ("ana-tie-later", "analyses", "qmsr_oracle/analyses/removal.py",
     "key=lambda i: (v(cur & ~(1 << i)), -i))", "key=lambda i: (v(cur & ~(1 << i)), i))", ""),
    ("ana-tie-later-forward", "analyses", "qmsr_oracle/analyses/removal.py",
     "key=lambda i: (v(cur | 1 << i), -i))", "key=lambda i: (v(cur | 1 << i), i))", ""),
    ("ana-without-raw", "analyses", "qmsr_oracle/analyses/complementarity.py",
     "without_lam[:, 0] += w", "without_lam[:, 0] += 0.0", ""),
    ("ana-alone-weight", "analyses", "qmsr_oracle/analyses/complementarity.py",
     "alone_lam[:, 0] = 1.0 - w", "alone_lam[:, 0] = 1.0", ""),
    ("ana-rescue-tol", "analyses", "qmsr_oracle/analyses/complementarity.py",
     "rescued = harmful & (without < full - RESCUE_TOL)", "rescued = harmful & (without <= full)", ""),
    # -- router training terms and evaluation
    ("rout-drop-center", "router", "qmsr_oracle/router/train.py",
     "+ lam.prior * terms[\"prior\"] + lam.center * terms[\"center\"])", "+ lam.prior * terms[\"prior\"])", ""),
    ("rout-drop-distill", "router", "qmsr_oracle/router/train.py",
     "total = (total + lam.distill * terms[\"distill\"] + lam.rho * terms[\"rho\"]",
     "total = (total + lam.rho * terms[\"rho\"]", ""),
    ("rout-gain-share", "router", "qmsr_oracle/router/evaluate.py",
     "return float(\"nan\") if not gain > 0 else (router - raw) / gain",
     "return float(\"nan\") if not gain > 0 else (router - raw) / oracle", ""),
    ("rout-kept-strict", "router", "qmsr_oracle/router/evaluate.py",
     "kept = rho >= tau if tau > 0 else rho > 0", "kept = rho > tau if tau > 0 else rho > 0", ""),
    ("rout-best-fixed", "router", "qmsr_oracle/router/evaluate.py",
     "key=lambda n: (runs[n].metrics[\"ndcg@10\"], n))", "key=lambda n: (-runs[n].metrics[\"ndcg@10\"], n))", ""),
    # -- boundary constants
    ("num-granule-floor", "numerics", "solvers/exact_dots.py", "_MIN_GRANULE_EXP = -537",
     "_MIN_GRANULE_EXP = -540", ""),
    ("num-bound-exp", "numerics", "solvers/exact_dots.py", "_BOUND_EXP = 52", "_BOUND_EXP = 53", ""),
    ("num-sym-tol", "numerics", "solvers/intervals/_api.py", "bad = asym > 1e-6 * scale",
     "bad = asym > 1e-5 * scale", ""),
]


def _copy_tree(dest: pathlib.Path) -> None:
    """The committed tree (HEAD) in ``dest``."""
    archive = subprocess.run(["git", "-C", str(ROOT), "archive", "HEAD"], capture_output=True, check=True).stdout
    subprocess.run(["tar", "-x", "-C", str(dest)], input=archive, check=True)


def run_mutant(tree: pathlib.Path, mutant, *, timeout: float, env) -> dict:
    mid, area, rel, old, new, note = mutant
    path = tree / rel
    text = path.read_text()
    if text.count(old) != 1:
        return {"id": mid, "area": area, "file": rel, "result": "invalid",
                "note": f"snippet found {text.count(old)} times"}
    path.write_text(text.replace(old, new))
    t0 = time.perf_counter()
    try:
        proc = subprocess.run([sys.executable, "-m", "pytest", "-x", "-q", "-p", "no:cacheprovider", "-m", "not slow",
                               *TESTS[area]], cwd=tree, env=env, capture_output=True, text=True, timeout=timeout)
        result = "survived" if proc.returncode == 0 else "killed"
        tail = [line for line in proc.stdout.splitlines() if line.startswith("FAILED")][:1]
    except subprocess.TimeoutExpired:
        result, tail = "timeout", []
    finally:
        path.write_text(text)
    return {"id": mid, "area": area, "file": rel, "result": result, "seconds": round(time.perf_counter() - t0, 1),
            "equivalent": note.startswith("equivalent"), "note": note, "killed_by": tail[0][7:] if tail else None}


def markdown(report: dict) -> str:
    """The report as docs/testing.md shows it: the score, then one row per area, then the survivors."""
    lines = [f"Killed {report['killed']} of {report['n_scored']} non-equivalent mutants "
             f"(**{report['score']:.1%}**; {report['timeout']} timeouts counted as not killed; "
             f"equivalent: {', '.join(report['equivalent']) or 'none'}; "
             f"invalid: {', '.join(report['invalid']) or 'none'}).",
             "", "| area | mutants | killed | survived |", "|---|---|---|---|"]
    areas = {}
    for r in report["results"]:
        a = areas.setdefault(r["area"], [0, 0, []])
        a[0] += 1
        a[1] += r["result"] == "killed"
        if r["result"] != "killed":
            a[2].append(f"{r['id']} ({r['result']})")
    for area, (n, k, left) in areas.items():
        lines.append(f"| {area} | {n} | {k} | {', '.join(left) or '-'} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--only", help="comma-separated areas (" + ", ".join(TESTS) + ") or mutant ids")
    p.add_argument("--out", help="JSON report to write")
    p.add_argument("--timeout", type=float, default=600.0, help="seconds per mutant")
    p.add_argument("--list", action="store_true")
    p.add_argument("--markdown", metavar="JSON", help="print the Markdown table of a report written by --out")
    args = p.parse_args(argv)
    if args.markdown:
        print(markdown(json.loads(pathlib.Path(args.markdown).read_text())))
        return 0
    chosen = MUTANTS
    if args.only:
        want = set(args.only.split(","))
        chosen = [m for m in MUTANTS if m[0] in want or m[1] in want]
    if args.list:
        for m in chosen:
            print(f"{m[0]:28} {m[1]:9} {m[2]}")
        return 0
    results = []
    with tempfile.TemporaryDirectory(prefix="qmsr-mutation-") as tmp:
        tree = pathlib.Path(tmp) / "tree"
        tree.mkdir()
        _copy_tree(tree)
        env = dict(os.environ, PYTHONPATH=str(tree), QMSR_ORACLE_HOME=str(pathlib.Path(tmp) / "home"),
                   NUMBA_CACHE_DIR=str(pathlib.Path(tmp) / "numba"))
        for m in chosen:
            r = run_mutant(tree, m, timeout=args.timeout, env=env)
            results.append(r)
            print(f"{r['id']:28} {r['result']:9} {r.get('seconds', '')}", flush=True)
    scored = [r for r in results if r["result"] in ("killed", "survived", "timeout") and not r.get("equivalent")]
    killed = sum(r["result"] == "killed" for r in scored)
    report = {"n_mutants": len(results), "n_scored": len(scored), "killed": killed,
              "timeout": sum(r["result"] == "timeout" for r in scored),
              "survived": [r["id"] for r in scored if r["result"] == "survived"],
              "equivalent": [r["id"] for r in results if r.get("equivalent")],
              "invalid": [r["id"] for r in results if r["result"] == "invalid"],
              "score": round(killed / len(scored), 4) if scored else None, "results": results}
    if scored:
        print(f"killed {killed} of {len(scored)} non-equivalent mutants ({report['score']:.1%})")
    if args.out:
        pathlib.Path(args.out).write_text(json.dumps(report, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
