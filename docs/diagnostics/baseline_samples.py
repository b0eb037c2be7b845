"""The whole-shape baseline's first samples, as the evaluation draws them
(``sample_shape_meshes(model, n, seed=0)``), one row per cached baseline folder.
baseline_samples.py OUT.png N BASELINE_DIR...   e.g.
baseline_samples.py out/b.png 6 runs/chair/baselines_s52 runs/chair/baselines"""
import sys
from pathlib import Path
from weights_tools import baselines as B
from weights_tools.render import render_contact_sheet

out, n, dirs = sys.argv[1], int(sys.argv[2]), sys.argv[3:]
shapes, names = [], []
for d in dirs:
    model, info = B.load_shape_ae(Path(d))
    meshes, _ = B.sample_shape_meshes(model, n, seed=0)
    shapes += [[(v, f, "shape")] for v, f in meshes]
    names += [f"{info['epochs']} ep, #{k}" for k in range(len(meshes))]
render_contact_sheet(shapes, out, cols=n, tile=200, names=names,
                     title="whole-shape baseline: " + " | ".join(dirs))
print("wrote", out)
