"""What the weak-ridge join (extract.join_weak_pieces) changes in a label's meshes: real training
parts reconstructed by the bundle, and the parts of the evaluation's seed-set-0 syntheses, meshed
with and without it. joined_pieces.py CATEGORY DATA PSN LABEL N_REAL
Prints how many meshes change and grow, and for the real parts the largest error of the mesh's
box sides against the real mesh's, in the part frame (shape box largest side 1 after scaling)."""
import sys
import numpy as np
import torch
from weights_tools.dataset import load_dataset
from weights_tools.evaluate import open_session
from diverse_parts.engine import pipeline
from diverse_parts.engine.assembly import PartMesh
from diverse_parts.engine.extract import JOIN_FRACTION
from common import seed_set0_leaves

cat, data, psn, label, n_real = sys.argv[1], sys.argv[2], sys.argv[3], sys.argv[4], int(sys.argv[5])
ds = load_dataset(data)
se = open_session(cat, f"diverse_parts/weights/{cat}")
m = se.models


def boxes(z) -> tuple[np.ndarray, np.ndarray]:
    """The part-frame mesh box sides without and with the join."""
    out = []
    for join in (None, JOIN_FRACTION):
        v, _ = pipeline.mesh_latent(m, torch.as_tensor(z, dtype=torch.float32), 64,
                                    join_fraction=join)
        out.append(v.max(0) - v.min(0))
    return out[0], out[1]


def summary(name, pairs, real=None):
    grow = np.array([(j - b).max() for b, j in pairs])
    print(f"{name}: {len(pairs)} parts, {(np.abs(grow) > 0).sum()} meshes change, "
          f"{(grow > 0.05).sum()} grow by more than 0.05 on some side")
    if real is not None:
        eb = np.array([np.abs(b - r).max() for (b, _), r in zip(pairs, real)])
        ej = np.array([np.abs(j - r).max() for (_, j), r in zip(pairs, real)])
        print(f"  largest box-side error against the real mesh: mean {eb.mean():.4f} -> "
              f"{ej.mean():.4f}; over 0.1: {(eb > 0.1).sum()} -> {(ej > 0.1).sum()}")


train = set(int(s) for s in ds.train_shapes)
ps = [p for p in range(len(ds.label)) if ds.label_name(p) == label
      and int(ds.shape_index[p]) in train]
pairs, real = [], []
for p in np.random.default_rng(0).permutation(ps)[:n_real]:
    v, f = ds.part_mesh(int(p))
    s, t = float(ds.scale[p]), np.asarray(ds.translation[p], np.float64)
    pairs.append(boxes(se.as_start(PartMesh(v, f, label=label), s, t).latent))
    real.append((v.max(0) - v.min(0)) / s)
summary(f"real training {label}, reconstructed", pairs, real)
synth = [boxes(p.latent) for _, leaf in seed_set0_leaves(se, ds, psn)
         for p in leaf.parts[1:] if p.label == label]
summary(f"{psn} {label}, seed set 0", synth)
