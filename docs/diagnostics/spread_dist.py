"""Session 47: Chamfer distances of saved syntheses to the test shapes and to each other (2048 points)."""
import sys, time, numpy as np
sys.path.insert(0, '.')
from weights_tools import metrics
f = sys.argv[1]
d = np.load(f)
keys = sorted(k for k in d.files if k[-1].isdigit() and not k.startswith('test'))
gen = np.concatenate([d[k] for k in keys])
ok = np.concatenate([d[k + '_ok'] for k in keys])
test = d['test']
print(len(gen), ok.mean())
t = time.time()
dgt = metrics.chamfer_matrix(gen, test, workers=2); print('gt', time.time() - t)
t = time.time()
dgg = metrics.chamfer_matrix(gen, gen, same=True, workers=2); print('gg', time.time() - t)
np.savez(f.replace('.npz', '_dist_s47.npz'), dgt=dgt, dgg=dgg)
