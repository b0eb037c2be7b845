"""Render synthesized shapes (evaluation seeds) with their parts' pieces:
show.py CAT PSN OUT.png K... (env WEIGHTS: a bundle other than the shipped one)"""
import os, sys
sys.path.insert(0, '.')
import bpy
from weights_tools.evaluate import open_session
from weights_tools.dataset import load_dataset
from diverse_parts.render import render_contact_sheet
from common import grown_once
cat, psn, out, ks = sys.argv[1], sys.argv[2], sys.argv[3], [int(a) for a in sys.argv[4:]]
s = open_session(cat, os.environ.get('WEIGHTS', f'diverse_parts/weights/{cat}'))
ds = load_dataset(f'data/{cat}')
shapes, names = [], []
for k in ks:
    leaf = grown_once(s, ds, psn, k)  # grown once, as the evaluation's tables do
    faults = leaf.faults()
    shapes.append([(p.verts, p.faces, p.label) for p in leaf.parts])
    names.append(f"{k}: " + ",".join(f"{p.label[:2]}{int(p.scores['detached_pieces'])}" for p in leaf.parts[1:])
                 + (" " + "; ".join(faults) if faults else ""))
render_contact_sheet(shapes, out, cols=4, tile=300, names=names)
