"""Session 47: the data's own COV under the same spread (100 kept of 200 random training shapes)."""
import sys, numpy as np
sys.path.insert(0, '.')
from weights_tools import evaluate as E, metrics as M
from weights_tools.dataset import load_dataset
from diverse_parts.engine import spread as S
cat, data = sys.argv[1], sys.argv[2]
ds = load_dataset(data)
test = E.test_points(ds, ds.test_shapes[:100])
train = E.test_points(ds, ds.train_shapes)
dtt = M.chamfer_matrix(train, test, workers=1)
dss = S.chamfer_matrix(list(train[:, :S.SPREAD_POINTS]))
cov = lambda idx: 100 * len(np.unique(dtt[idx].argmin(1))) / dtt.shape[1]
mmd = lambda idx: 1e3 * dtt[idx].min(0).mean()
rows = {'random 100': [], 'spread 100 of 200': []}
for r in range(20):
    g = np.random.default_rng([r, 47])
    pool = g.choice(len(train), 200, replace=False)
    rows['random 100'].append((cov(pool[:100]), mmd(pool[:100])))
    keep = pool[S.farthest_first(dss[np.ix_(pool, pool)], 100)]
    rows['spread 100 of 200'].append((cov(keep), mmd(keep)))
for k, v in rows.items():
    v = np.array(v)
    print(f'{cat} training {k}: COV {v[:,0].mean():.1f} +- {v[:,0].std(ddof=1):.1f}  MMD {v[:,1].mean():.3f}  (20 draws)')
