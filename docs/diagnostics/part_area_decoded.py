"""Real vs decoded (PCN reconstruction at true placement, meshed at 64) part areas."""
import sys, json, numpy as np, torch
from weights_tools.dataset import load_dataset
from weights_tools.evaluate import open_session
from diverse_parts.engine import pipeline
from diverse_parts.engine.assembly import PartMesh
from diverse_parts.engine.assembly import Frame
cat, data, per, out = sys.argv[1], sys.argv[2], int(sys.argv[3]), sys.argv[4]
def area(v, f):
    v = np.asarray(v, np.float64); a = v[f[:, 1]] - v[f[:, 0]]; b = v[f[:, 2]] - v[f[:, 0]]
    return 0.5 * np.linalg.norm(np.cross(a, b), axis=1).sum()
ds = load_dataset(data)
se = open_session(cat, f"diverse_parts/weights/{cat}")
train = set(int(s) for s in ds.train_shapes)
rows = []
rng = np.random.default_rng(0)
labs = np.asarray(ds.label)
for li in np.unique(labs):
    ps = [p for p in np.flatnonzero(labs == li) if int(ds.shape_index[p]) in train]
    ps = rng.permutation(ps)[:per]
    for p in ps:
        v, f = ds.part_mesh(int(p)); s, t = float(ds.scale[p]), np.asarray(ds.translation[p], np.float64)
        real = se.as_start(PartMesh(v, f, label=ds.label_name(int(p))), s, t)
        dv, df = pipeline.mesh_latent(se.models, torch.as_tensor(real.latent), 64)
        dv = pipeline.to_world(dv, s, t, Frame((0, 0, 0), 1.0))
        rows.append((ds.label_name(int(p)), int(p), area(v, f), area(dv, df)))
json.dump(rows, open(out, "w")); print("done", len(rows))
