"""dgt (2048 points, exact, as the evaluation) and dgg (512 points, as the spread) for a saved npz."""
import sys, time, numpy as np
sys.path.insert(0, '.')
from weights_tools import metrics as M
from diverse_parts.engine import spread as S
f = sys.argv[1]; d = np.load(f)
keys = sorted(k for k in d.files if k[-1].isdigit() and not k.startswith('test'))
gen = np.concatenate([d[k] for k in keys]).astype(np.float64); test = d['test'].astype(np.float64)
sets = np.concatenate([[j] * len(d[k]) for j, k in enumerate(keys)])
t = time.time(); dgt = M.chamfer_matrix(gen, test, workers=1); print('gt', time.time() - t, flush=True)
t = time.time(); dgg = S.chamfer_matrix(list(gen[:, :S.SPREAD_POINTS])); print('gg', time.time() - t)
np.savez(f.replace('.npz', '_dist512_s47.npz'), dgt=dgt, dgg=dgg, sets=sets)
