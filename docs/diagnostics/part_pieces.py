"""Pieces of chair legs: synthesized (seed set 0, grown once) against the PCN's reconstructions
of real training legs. part_pieces.py PSN N_REAL OUT.json"""
import sys, json, numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from weights_tools.dataset import load_dataset
from weights_tools.evaluate import open_session
from common import decoded_at_placement, seed_set0_leaves

psn, n_real, out = sys.argv[1], int(sys.argv[2]), sys.argv[3]


def pieces(v, f):
    """Area share of each face-connected piece, largest first."""
    v = np.asarray(v, np.float64)
    a = 0.5 * np.linalg.norm(np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]), axis=1)
    e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]]])
    g = coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(len(v), len(v)))
    _, lab = connected_components(g, directed=False)
    share = np.bincount(lab[f[:, 0]], weights=a) / a.sum()
    return sorted(share[share > 0].tolist(), reverse=True), float(a.sum())


ds = load_dataset("data/chair")
se = open_session("chair", "diverse_parts/weights/chair")
rows = {"synth": [], "real": []}
for k, leaf in seed_set0_leaves(se, ds, psn):
    for s in leaf.parts:
        if s.label == "legs":
            rows["synth"].append((k, *pieces(s.verts, s.faces), ",".join(leaf.faults())))
train = set(int(s) for s in ds.train_shapes)
legs = [p for p in np.flatnonzero(np.asarray(ds.label) == ds.meta["labels"].index("legs"))
        if int(ds.shape_index[p]) in train]
for p in np.random.default_rng(0).permutation(legs)[:n_real]:
    v, f = ds.part_mesh(int(p))
    rows["real"].append((int(p), *pieces(*decoded_at_placement(se, ds, int(p))),
                         ",".join(f"{x:.2f}" for x in pieces(v, f)[0][:6])))
json.dump(rows, open(out, "w"))
print("done", len(rows["synth"]), len(rows["real"]))
