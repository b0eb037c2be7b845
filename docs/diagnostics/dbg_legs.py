"""Trace the rounds of the demo's k-th shape: dbg_legs.py K [PSN]"""
import sys, numpy as np, torch
from scipy import ndimage
sys.path.insert(0, '.')
from diverse_parts.engine.session import Session
from diverse_parts.engine import pipeline, selection
from diverse_parts.api import shape_seed
s = Session('chair')
orig_sd = pipeline.select_diverse
orig_cs = pipeline.candidate_scores
cap = {}
def cs(models, cond, filters, labels, t, placed, asm32, fine=None):
    sc = orig_cs(models, cond, filters, labels, t, placed, asm32, fine=fine)
    cap.update(labels=labels, placed=placed, asm32=asm32, sc=sc)
    return sc
def sd(lat, n, scores, cfg, allowed=None, existing=None):
    r, st = orig_sd(lat, n, scores, cfg, allowed=allowed, existing=existing)
    names = [s.models.labels[int(i)] for i in cap['labels']]
    dist = ndimage.distance_transform_edt(~cap['asm32'])
    occ = cap['placed'][:, 0].numpy() >= cfg.occupancy
    for k in range(len(lat)):
        if allowed is not None and not allowed[k]: continue
        g = dist[occ[k]].min() if occ[k].any() else -1
        lab, npieces = ndimage.label(occ[k])
        print(f"  cand {k:2d} {names[k]:5s} vol {scores.volume[k]:5d} contact {bool(scores.contact[k])} mis {bool(scores.misordered[k])} ov {scores.overlap[k]:.2f} gap32 {g:.1f} pieces32 {npieces} rank {r.index(k) if k in r else None}")
    return r, st
pipeline.candidate_scores = cs
pipeline.select_diverse = sd
orig = pipeline.propose
def spy(models, cond, n, model, seed, label=None, *a, **k):
    print('round', label)
    sug, st, tm = orig(models, cond, n, model, seed, label, *a, **k)
    for x in sug:
        print('  ->', x.label, np.round(x.translation, 3), round(x.scale,3), {k: (round(v,3) if isinstance(v,float) else v) for k,v in x.scores.items()})
    return sug, st, tm
pipeline.propose = spy
k = int(sys.argv[1]) if len(sys.argv) > 1 else 0
leaf = s.synthesize(iterations=3, branching=1, seed=shape_seed(0, k), model=sys.argv[2] if len(sys.argv) > 2 else 'cimle')[0]
