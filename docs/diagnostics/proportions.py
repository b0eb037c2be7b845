"""Proportions of the point sets an evaluation scored (its --save-shapes file): each shape's
normalised box (longest side 1) and where its surface lies along z, for the test shapes, the
training shapes and every synthesized set; then each synthesized set of 100 rescaled per axis
so that its mean box is the test shapes', and scored again (a diagnostic: how much of COV a
bias in proportions explains, not a method).
proportions.py DATA SAVED.npz"""
import sys
import numpy as np
from weights_tools.dataset import load_dataset
from weights_tools import evaluate as E, metrics as M
from diverse_parts.engine.spread import normalise_points

ds = load_dataset(sys.argv[1])
saved = np.load(sys.argv[2])
test = saved["test"].astype(np.float64)
sets = {"test": test, "train": E.test_points(ds, ds.train_shapes),
        **{k: saved[k].astype(np.float64) for k in saved if saved[k].ndim == 3 and k != "test"}}


def extent(p):
    return p.max(1) - p.min(1)


def z_profile(p, bins=10):
    return np.mean([np.histogram(x[:, 2] - x[:, 2].min(), bins=bins, range=(0, 1))[0] / len(x)
                    for x in p], 0)


for name, p in sets.items():
    e = extent(p)
    print(f"{name:10s} n={len(p):4d}  box x {e[:, 0].mean():.3f} +- {e[:, 0].std():.3f}  "
          f"y {e[:, 1].mean():.3f} +- {e[:, 1].std():.3f}  z {e[:, 2].mean():.3f}")
    print("           surface share by z tenth:", " ".join(f"{v:.3f}" for v in z_profile(p)))
target = extent(test).mean(0)
for name, p in sets.items():
    if name in ("test", "train"):
        continue
    factor = target / extent(p).mean(0)
    q = np.stack([normalise_points(x * factor) for x in p])
    before, after = (M.set_metrics(x, test, seed=0)[0].scaled() for x in (p, q))
    print(name, "rescaled by", np.round(factor, 3), "  ".join(
        f"{k} {before[k]:.3f} -> {after[k]:.3f}" for k in ("cov_pct", "mmd_e3", "jsd_e2")))
