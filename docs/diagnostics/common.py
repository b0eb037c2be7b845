"""Loops the diagnostics share: the evaluation's seed-set-0 syntheses, and a real part as the
bundle reconstructs it at its true placement. Run the scripts from the repository root
(``PYTHONPATH=. python docs/diagnostics/x.py``): this folder is then first on sys.path."""
from __future__ import annotations

import numpy as np
import torch

from diverse_parts.engine import pipeline
from diverse_parts.engine.assembly import AssemblyError, Frame, PartMesh


def grown_once(se, ds, psn: str, k: int):
    """The evaluation's k-th synthesis of seed set 0, grown as its synthesis section grows it
    (seed k, as many rounds as the k-th test shape has parts less one, no regrowth); raises
    AssemblyError where that synthesis stops."""
    rounds = len(ds.parts_of_shape(int(ds.test_shapes[k]))) - 1
    return se.synthesize(iterations=rounds, branching=1, seed=k, model=psn, retries=0)[0]


def seed_set0_leaves(se, ds, psn: str, n: int = 100):
    """(k, leaf) for the first ``n`` test shapes (``grown_once``); a synthesis that stops is
    skipped."""
    for k in range(min(n, len(ds.test_shapes))):
        try:
            yield k, grown_once(se, ds, psn, k)
        except AssemblyError:
            continue


def decoded_at_placement(se, ds, p: int, res: int = 64) -> tuple[np.ndarray, np.ndarray]:
    """Dataset part ``p`` encoded by the bundle and decoded at ``res``^3, placed at its real
    scale and translation in the shape frame: (verts, faces)."""
    v, f = ds.part_mesh(int(p))
    s, t = float(ds.scale[p]), np.asarray(ds.translation[p], np.float64)
    real = se.as_start(PartMesh(v, f, label=ds.label_name(int(p))), s, t)
    dv, df = pipeline.mesh_latent(se.models, torch.as_tensor(real.latent), res)
    return pipeline.to_world(dv, s, t, Frame((0, 0, 0), 1.0)), df
