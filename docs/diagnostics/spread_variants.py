"""Session 47: five ways of keeping 100 of two seed sets' 200 syntheses, scored against the test shapes
(args: the saved npz, its distances from spread_dist512.py or spread_dist.py)."""
import sys, numpy as np
sys.path.insert(0, '.')
from weights_tools import metrics as M
from diverse_parts.engine import spread as S
f, df = sys.argv[1], sys.argv[2]
s = np.load(f); keys = sorted(k for k in s.files if k[-1].isdigit() and not k.startswith('test'))
gen = np.concatenate([s[k] for k in keys]); test = s['test']
d = np.load(df); dgt, dgg = d['dgt'], d['dgg']
sizes = [len(s[k]) for k in keys]; starts = np.r_[0, np.cumsum(sizes)]
K = 100
def stats(idx): return (100 * len(np.unique(dgt[idx].argmin(1))) / dgt.shape[1], 1e3 * dgt[idx].min(0).mean(), 1e2 * M.jsd(gen[idx], test))
def kcenter(sub): return S.farthest_first(sub, K)
def dart(sub):
    def run(tau):
        kept = []
        for i in range(len(sub)):
            if not kept or sub[i, kept].min() >= tau: kept.append(i)
        return kept
    lo, hi = 0.0, float(sub.max())
    for _ in range(30):
        mid = (lo + hi) / 2
        if len(run(mid)) >= K: lo = mid
        else: hi = mid
    return run(lo)[:K]
def prune(sub):
    keep = list(range(len(sub))); D = sub + np.diag(np.full(len(sub), np.inf))
    while len(keep) > K:
        ss = D[np.ix_(keep, keep)]; i = int(ss.min(1).argmin()); j = int(ss[i].argmin())
        sec = np.sort(ss, 1)[:, 1]; keep.pop(i if sec[i] < sec[j] else j)
    return keep
def guarded(sub, q=0.9, k=5):
    knn = np.sort(sub, 1)[:, k]; ok = np.nonzero(knn <= np.quantile(knn, q))[0]
    return ok[S.farthest_first(sub[np.ix_(ok, ok)], K)]
def dup_first(sub):  # drop the later of each closest pair, in grown order
    keep = list(range(len(sub))); D = sub + np.diag(np.full(len(sub), np.inf))
    while len(keep) > K:
        ss = D[np.ix_(keep, keep)]; i = int(ss.min(1).argmin()); j = int(ss[i].argmin())
        keep.pop(max(i, j))
    return keep
methods = {'random': lambda sub: list(range(K)), 'kcenter': kcenter, 'dart': dart, 'prune': prune, 'guard90': guarded, 'dup_later': dup_first}
n = len(keys)
for name, fn in methods.items():
    r = []
    for a in range(n):
        b = (a + 1) % n
        pool = np.r_[starts[a]:starts[a+1], starts[b]:starts[b+1]]
        sub = dgg[np.ix_(pool, pool)]
        r.append(stats(pool[np.asarray(fn(sub))]))
    v = np.array(r)
    print(f'{name:10s} COV {v[:,0].mean():.1f} ({" ".join(str(round(x)) for x in v[:,0])})  MMD {v[:,1].mean():.3f}  JSD {v[:,2].mean():.2f}', flush=True)
