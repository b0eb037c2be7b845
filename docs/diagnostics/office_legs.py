"""Office (star) bases: the seed-set-0 syntheses' legs typed office (nearest training code) against
the real training ones. office_legs.py PSN (chair, data/chair, the shipped bundle)
Per part: scale, mesh box x and y, and the voxel reconstruction's x (occupancy 0.5) times the
scale, each as a share of the whole shape's box x (the mesh's y: of its y): whether a narrow base
is the code's (narrow voxels too) or the meshing's (wide voxels, narrow mesh)."""
import sys, numpy as np, torch
from weights_tools.dataset import load_dataset
from weights_tools.evaluate import open_session
from weights_tools.part_types import dataset_types, type_index
from common import seed_set0_leaves
psn = sys.argv[1]
ds = load_dataset("data/chair"); se = open_session("chair", "diverse_parts/weights/chair"); m = se.models
types, _ = dataset_types(ds); idx = type_index(m, ds, types)
def vox_w(z):
    with torch.no_grad():
        v = torch.sigmoid(m.autoencoder.decode(torch.as_tensor(z, dtype=torch.float32)[None]))[0, 0].numpy()
    a = np.argwhere(v > 0.5); return (a.max(0) - a.min(0) + 1) / v.shape[0]
rows = []
for k, leaf in seed_set0_leaves(se, ds, psn):
    allv = np.concatenate([p.verts for p in leaf.parts]); box = allv.max(0) - allv.min(0)
    for p in leaf.parts[1:]:
        if p.label != "legs" or idx.type_of("legs", p.latent) != "office": continue
        vv = p.verts; mw = (vv.max(0) - vv.min(0)) / box
        rows.append((k, p.scale / box[0], mw[0], mw[1], vox_w(p.latent)[0] * p.scale / box[0]))
r = np.array(rows)
print(psn, "office legs (k, scale, mesh x, mesh y, voxels x):", len(r), "mean: scale/boxx %.3f mesh x %.3f y %.3f vox x %.3f" % tuple(r[:, 1:].mean(0)))
# real: training office legs, at their true scale
real = []
for sh in ds.train_shapes[:200]:
    if types[int(sh)].get("legs") != "office": continue
    ps = ds.parts_of_shape(int(sh)); allv = np.concatenate([ds.part_mesh(int(q))[0] for q in ps]); box = allv.max(0) - allv.min(0)
    for q in ps:
        if ds.label_name(int(q)) != "legs": continue
        v, f = ds.part_mesh(int(q))
        real.append((float(ds.scale[q]) / box[0], (v.max(0) - v.min(0))[0] / box[0]))
real = np.array(real); print("real office legs", len(real), "scale/boxx %.3f mesh x %.3f" % tuple(real.mean(0)))
for row in rows[:12]:
    print(np.round(row, 3))
