"""What repeats in a batch cost COV: 100 training shapes drawn without repeats (the training-set
row's draws) against 100 drawn with them (as independent draws of a kernel prior's rows are),
400 draws each, scored against the evaluation's test shapes.
repeats.py DATA   e.g. PYTHONPATH=. python docs/diagnostics/repeats.py data/guitar_dj"""
import sys

import numpy as np

from weights_tools import evaluate as E
from weights_tools import metrics as M
from weights_tools.dataset import load_dataset

ds = load_dataset(sys.argv[1])
test = E.test_points(ds, ds.test_shapes[:E.N_FULL])
train = E.test_points(ds, ds.train_shapes)
d = M.chamfer_matrix(train, test, workers=E.KD_WORKERS)
rng = np.random.default_rng(0)
for repeats in (False, True):
    picks = [rng.choice(len(train), E.N_FULL, replace=repeats) for _ in range(400)]
    cov = [100 * M.coverage(d[p]) for p in picks]
    distinct = np.mean([len(np.unique(p)) for p in picks])
    print(f"{sys.argv[1]} {'with' if repeats else 'without'} repeats: COV {np.mean(cov):.2f} "
          f"+- {np.std(cov, ddof=1):.2f}, {distinct:.1f} distinct shapes of {E.N_FULL}",
          flush=True)
