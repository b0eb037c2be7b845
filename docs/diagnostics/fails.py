"""Which of the evaluation's syntheses fail (AssemblyError): fails.py CAT PSN N"""
import sys, numpy as np, torch
sys.path.insert(0, '.')
from weights_tools.evaluate import open_session
from weights_tools.dataset import load_dataset
from diverse_parts.engine.assembly import AssemblyError
torch.set_num_threads(1)
cat, psn, n = sys.argv[1], sys.argv[2], int(sys.argv[3])
s = open_session(cat, f'diverse_parts/weights/{cat}')
ds = load_dataset(f'data/{cat}')
bad = []
for k, sh in enumerate(ds.test_shapes[:n]):
    try:
        s.synthesize(iterations=len(ds.parts_of_shape(int(sh))) - 1, branching=1, seed=k, model=psn,
                    retries=0)  # grown once, as the evaluation's tables do
    except AssemblyError as e:
        bad.append(k); print(k, e, flush=True)
print(cat, psn, "failed", bad)
