"""Part boxes: synthesized parts (seed set 0, the eval's loop, retries 0) against the PCN's
reconstructions of real training parts (decoded at their true placement, meshed at 64).
part_boxes.py CATEGORY DATA PSN N_REAL_PER_LABEL OUT.json
Each row: label, id, part box size (x, y, z), the shape box's size, the part's area, faults."""
import sys, json, numpy as np
from weights_tools.dataset import load_dataset
from weights_tools.evaluate import open_session
from common import decoded_at_placement, seed_set0_leaves

cat, data, psn, per, out = sys.argv[1], sys.argv[2], sys.argv[3], int(sys.argv[4]), sys.argv[5]


def area(v, f):
    v = np.asarray(v, np.float64)
    return float(0.5 * np.linalg.norm(np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]), axis=1).sum())


def size(vs):
    v = np.concatenate([np.asarray(x, np.float64) for x in vs])
    return (v.max(0) - v.min(0)).tolist()


ds = load_dataset(data)
se = open_session(cat, f"diverse_parts/weights/{cat}")
rows = {"synth": [], "real": []}
for k, leaf in seed_set0_leaves(se, ds, psn):
    whole = size([s.verts for s in leaf.parts])
    for s in leaf.parts:
        rows["synth"].append((s.label, k, size([s.verts]), whole, area(s.verts, s.faces),
                              ",".join(leaf.faults())))
train = set(int(s) for s in ds.train_shapes)
labs = np.asarray(ds.label)
rng = np.random.default_rng(0)
for li in np.unique(labs):
    ps = [p for p in np.flatnonzero(labs == li) if int(ds.shape_index[p]) in train]
    for p in rng.permutation(ps)[:per]:
        v, f = ds.part_mesh(int(p))
        name = ds.label_name(int(p))
        dv, df = decoded_at_placement(se, ds, int(p))
        others = [ds.part_mesh(int(q))[0] for q in ds.parts_of_shape(int(ds.shape_index[p]))]
        rows["real"].append((name, int(p), size([dv]), size(others), area(dv, df), size([v])))
json.dump(rows, open(out, "w"))
print("done", len(rows["synth"]), len(rows["real"]))
