"""What a systematic distortion of real shapes costs COV: the training shapes squashed or
stretched along z (then normalised again, as the evaluation normalises every shape), scored as
the training-set row's 200 draws of 100 against the 100 test shapes; and a per-shape random z
scale of the same size for comparison (no systematic shift).
cov_distortion.py DATA Z_SCALE...   e.g. cov_distortion.py data/chair 0.96 0.98 1.02"""
import sys
import numpy as np
from weights_tools.dataset import load_dataset
from weights_tools import evaluate as E
from diverse_parts.engine.spread import normalise_points

ds = load_dataset(sys.argv[1])
test = E.test_points(ds, ds.test_shapes[:E.N_FULL])
train = E.test_points(ds, ds.train_shapes)
rng = np.random.default_rng(1)


def z_scaled(p, factors):
    q = p.copy()
    q[..., 2] *= np.asarray(factors, np.float64).reshape(-1, 1)
    return np.stack([normalise_points(x) for x in q])


variants = [("real", train)]
variants += [(f"z x {s}", z_scaled(train, np.full(len(train), float(s)))) for s in sys.argv[2:]]
variants.append(("z x N(1, 0.04) per shape", z_scaled(train, rng.normal(1.0, 0.04, len(train)))))
for name, p in variants:
    r = E.reference_draws(p, test, E.N_FULL, seed=0)
    print(f"{name:26s} COV {r['cov_pct']['mean']:.1f} +- {r['cov_pct']['sd']:.1f}  "
          f"MMD {r['mmd_e3']['mean']:.3f}  JSD {r['jsd_e2']['mean']:.3f}", flush=True)
