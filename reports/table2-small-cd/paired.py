import sys, json, numpy as np
from qmsr_oracle import load_stats, metrics
from qmsr_oracle.router import load_router
from qmsr_oracle.router.data import load_split, held_out_samples
from qmsr_oracle.router.train import routed_scores
cache, rdir = sys.argv[1], sys.argv[2]
st = load_stats(cache); r = load_router(rdir)
test = st.select("test")
cols = np.array([0] + [st.experts.index(e) + 1 for e in r.meta["experts"]])
d = load_split(st, test, cols=cols, cache_path=cache)
s, iou, q, rho = routed_scores(r, d, float(r.meta["tau_rho"]))
rows, off = st.pairs_of(test)
nr = metrics.evaluate(s, iou, off).per_sample["ndcg@10"]
nw = metrics.evaluate(st.a[rows, 0], iou, off).per_sample["ndcg@10"]
un = held_out_samples(st, test)
out = {}
for name, m in (("seen", ~un), ("unseen", un), ("all", np.ones_like(un))):
    dlt = (nr - nw)[m]
    out[name] = {"router-raw": float(dlt.mean()), "paired_se": float(dlt.std(ddof=1) / np.sqrt(dlt.size)), "n": int(dlt.size)}
print(json.dumps(out))
