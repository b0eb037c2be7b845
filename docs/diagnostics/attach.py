"""Parts of synthesized shapes that stay off the rest (the snap's gap > 1 voxel at 64^3 or a
detached piece), per label: n shapes as the evaluation synthesizes them (seed k, the part count
of the k-th test shape). Run from a checkout: attach.py CAT PSN N"""
import sys, json, numpy as np, torch
sys.path.insert(0, '.')
from collections import Counter
from weights_tools.evaluate import open_session
from weights_tools.dataset import load_dataset
torch.set_num_threads(1)
cat, psn, n = sys.argv[1], sys.argv[2], int(sys.argv[3])
s = open_session(cat, f'diverse_parts/weights/{cat}')
ds = load_dataset(f'data/{cat}')
parts, off, shapes_off = Counter(), Counter(), 0
for k, sh in enumerate(ds.test_shapes[:n]):
    n_parts = len(ds.parts_of_shape(int(sh)))
    leaf = s.synthesize(iterations=n_parts - 1, branching=1, seed=k, model=psn,
                    retries=0)[0]  # grown once, as the evaluation's tables do
    parts.update(p.label for p in leaf.parts[1:])
    labels_off = leaf.parts_off()
    off.update(labels_off)
    shapes_off += bool(labels_off)
print(json.dumps({"category": cat, "psn": psn, "shapes": n, "shapes_with_a_part_off": shapes_off,
                  "off": dict(off), "parts": dict(parts)}))
