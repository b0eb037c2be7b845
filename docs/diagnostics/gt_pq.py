"""One-off: the evaluation's reference row (test shapes' own parts at true placement) on a dataset."""
import sys, json
import numpy as np
sys.path.insert(0, '.')
from weights_tools.dataset import load_dataset
from weights_tools import evaluate as E
for d in sys.argv[1:]:
    ds = load_dataset(d)
    bank = E.build_bank(ds)
    shapes = np.asarray(ds.test_shapes)[:100]
    s = E.summarise_rounds(E.ground_truth_rounds(ds, shapes, bank), E.N_SUGGESTIONS)
    print(d, ds.meta["hash"][:12], json.dumps({k: round(v, 2) for k, v in s.items() if k in ("vd", "sd", "vq", "pq", "pq_detached", "pq_overlap", "pq_outside")}))
