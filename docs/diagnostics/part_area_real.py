"""Per-label surface areas of the datasets' real part meshes (shape frame): part_area_real.py DATA..."""
import sys, numpy as np
from weights_tools.dataset import load_dataset
def area(v, f):
    v = np.asarray(v, np.float64); a = v[f[:, 1]] - v[f[:, 0]]; b = v[f[:, 2]] - v[f[:, 0]]
    return 0.5 * np.linalg.norm(np.cross(a, b), axis=1).sum()
for path in sys.argv[1:]:
    ds = load_dataset(path)
    labs = np.asarray(ds.label)
    A = np.array([area(*ds.part_mesh(p)) for p in range(len(labs))])
    vol = np.asarray(ds.placed_grid).reshape(len(labs), -1).astype(bool).sum(1) if hasattr(ds,'placed_grid') else None
    for li in np.unique(labs):
        a = A[labs == li]
        print(path, ds.label_name(int(np.flatnonzero(labs==li)[0])), len(a), "area pct 0/1/5/50:", np.round(np.percentile(a, [0, 1, 5, 50]), 4))
