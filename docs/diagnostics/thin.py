"""How often the 32^3 scoring misses real contact: test shapes' real parts scored as step 7
scores candidates (part pooled to 32^3 at >= occupancy, the rest pooled at >= 0.5, contact by
dilation of contact_reach) against contact at 64^3 (part within 1 voxel of the rest)."""
import sys, numpy as np, torch
from collections import defaultdict
from scipy import ndimage
sys.path.insert(0, '.')
from weights_tools.dataset import load_dataset
from diverse_parts.engine.models.pcn import prepare_volume
from diverse_parts.engine.selection import FilterConfig
cat = sys.argv[1]
ds = load_dataset(f"data/{cat}")
cfg = FilterConfig()
reach = cfg.contact_reach()
test = ds.test_shapes[:100]
st = defaultdict(lambda: np.zeros(5, int))  # n, empty32, touch64, touch64&miss32, miss32 with rest max-pooled
for sh in test:
    ps = list(ds.parts_of_shape(int(sh)))
    g = ds.placed_grids(ps).astype(bool)
    for j, p in enumerate(ps):
        rest = np.any(np.delete(g, j, 0), 0)
        part = g[j]
        t64 = (ndimage.binary_dilation(rest, iterations=1) & part).any()
        p32 = prepare_volume(part)[0, 0].numpy() >= cfg.occupancy
        r32 = prepare_volume(rest)[0, 0].numpy() >= 0.5
        r32max = prepare_volume(rest)[0, 0].numpy() > 0
        c32 = (ndimage.binary_dilation(r32, iterations=reach) & p32).any()
        c32m = (ndimage.binary_dilation(r32max, iterations=reach) & p32).any()
        lb = ds.label_name(p)
        st[lb] += [1, not p32.any(), t64, t64 and not c32, t64 and not c32m]
print(cat, "reach", reach, "occupancy", cfg.occupancy)
print("label: parts, empty at 32^3, touching at 64^3, of those missed at 32^3 (rest >= 0.5), missed (rest > 0)")
for lb, v in st.items():
    print(f"  {lb:8s} {v[0]:4d} {v[1]:4d} {v[2]:4d} {v[3]:4d} {v[4]:4d}")
