"""Per-part surface areas of 100 synthesized shapes (seed set 0, the eval's loop, retries 0)."""
import sys, numpy as np
from weights_tools.dataset import load_dataset
from diverse_parts.engine.session import Session
from diverse_parts.engine.assembly import AssemblyError
cat, data, psn, out = sys.argv[1:5]
def area(v, f):
    v = np.asarray(v, np.float64); a = v[f[:, 1]] - v[f[:, 0]]; b = v[f[:, 2]] - v[f[:, 0]]
    return 0.5 * np.linalg.norm(np.cross(a, b), axis=1).sum()
ds = load_dataset(data)
se = Session(cat, "diverse_parts/weights", threads=1)
rows = []
for k, sh in enumerate(ds.test_shapes[:100]):
    n = len(ds.parts_of_shape(int(sh)))
    try:
        leaf = se.synthesize(iterations=n - 1, branching=1, seed=k, model=psn, retries=0)[0]
    except AssemblyError:
        continue
    for j, s in enumerate(leaf.parts):
        rows.append((k, j, s.label, area(s.verts, s.faces), ",".join(leaf.faults())))
import json; json.dump(rows, open(out, "w"))
print("done", len(rows))
