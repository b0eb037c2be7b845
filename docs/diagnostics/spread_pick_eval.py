"""Session 47: COV / MMD / JSD of 100 kept of two seed sets' 200 syntheses, by random, k-center and k-medoids
(reads spread_dist.py's distances beside the saved npz)."""
import sys, numpy as np
sys.path.insert(0, '.')
from weights_tools import metrics as M
f = sys.argv[1]; d = np.load(f.replace('.npz', '_dist_s47.npz')); dgt, dgg = d['dgt'], d['dgg']
s = np.load(f); keys = sorted(k for k in s.files if k[-1].isdigit() and not k.startswith('test'))
gen = np.concatenate([s[k] for k in keys]); test = s['test']
K = 100
def stats(idx): return (100 * len(np.unique(dgt[idx].argmin(1))) / dgt.shape[1], 1e3 * dgt[idx].min(0).mean(), 1e2 * M.jsd(gen[idx], test))
def kcenter(sub, start):
    idx = [start]; dm = sub[start].copy()
    for _ in range(K - 1):
        j = int(dm.argmax()); idx.append(j); dm = np.minimum(dm, sub[j])
    return np.array(idx)
def kmedoids(sub, init):
    med = init.copy()
    for _ in range(50):
        a = sub[:, med].argmin(1); new = med.copy()
        for c in range(K):
            m = np.nonzero(a == c)[0]
            if len(m): new[c] = m[sub[np.ix_(m, m)].sum(1).argmin()]
        if (new == med).all(): break
        med = new
    return med
nsets = len(keys)
for factor in (2, 3):
    rows = {k: [] for k in ('random', 'kcenter0', 'kcenter_med', 'kmedoids', 'kc+kmed')}
    for a in range(nsets):
        pool = np.concatenate([np.arange(((a + i) % nsets) * 100, ((a + i) % nsets + 1) * 100) for i in range(factor)])
        sub = dgg[np.ix_(pool, pool)]
        med0 = int(sub.sum(1).argmin())
        rows['random'].append(stats(pool[:100]))
        rows['kcenter0'].append(stats(pool[kcenter(sub, 0)]))
        kc = kcenter(sub, med0)
        rows['kcenter_med'].append(stats(pool[kc]))
        rows['kmedoids'].append(stats(pool[kmedoids(sub, np.arange(100))]))
        rows['kc+kmed'].append(stats(pool[kmedoids(sub, kc)]))
    for k, v in rows.items():
        v = np.array(v); print(f'{factor}x {k:12s} COV {v[:,0].mean():.1f} ({" ".join(str(round(x)) for x in v[:,0])})  MMD {v[:,1].mean():.3f}  JSD {v[:,2].mean():.2f}')
