"""Which kinds of part a sampler draws, on procedural data: shares and nearest-shape agreement.

Procedural shapes carry the generator's choices (a chair's legs are round, office, basic or
support). A synthesized part carries no such record, so it is typed as the training part whose
PCN code is nearest its own, among the parts of its label. Two figures per label then say what
COV alone cannot say: how often each type is drawn against the training set, and how often a
synthesized shape's nearest test shape has the same type of that part, against the same rate of
the training shapes themselves (a type drawn often enough but unlike the real ones lands on test
shapes of other types). They need no seed sets of their own and are far less noisy than COV.
Each type's parts are also measured: their box's sides as shares of the shape's box (a chair's
star bases drawn two-thirds as wide as real ones: session 46 of docs/RESULTS.md).

Imported data (PQ-NET, OBJ, .blend) has no generator record: ``dataset_types`` returns None.
"""
from __future__ import annotations

from collections import Counter
from dataclasses import dataclass
from typing import Iterable, Sequence

import numpy as np
import torch
from scipy.spatial.distance import cdist

from diverse_parts.engine import pipeline

from .procedural import PART_TYPES, derive_seed, generate


def shape_index_of(name: str) -> int:
    """The batch index in a procedural shape's name (``chair_0042`` -> 42)."""
    return int(name.rsplit("_", 1)[1])


def dataset_types(ds) -> tuple[dict[int, dict[str, str]] | None, str]:
    """Each shape's part types ({label: type}, for the labels it has), regenerated from the
    dataset's generator seed, and a sentence; (None, why not) where the data has no types.

    The regenerated shape's labels must be the stored shape's, for every shape: a dataset made
    with another seed or another generator version is refused rather than typed wrongly."""
    category, meta = ds.meta.get("category"), ds.meta
    keys = PART_TYPES.get(category)
    if meta.get("source") != "procedural" or not keys:
        return None, f"the dataset's shapes ({meta.get('source')}) carry no part types"
    out: dict[int, dict[str, str]] = {}
    for sh in range(len(ds)):
        shape = generate(category, derive_seed(int(meta["seed"]), shape_index_of(ds.names[sh])))
        stored = sorted(ds.label_name(p) for p in ds.parts_of_shape(sh))
        if sorted(p.label for p in shape.parts) != stored:
            return None, (f"shape {ds.names[sh]} is not the generator's (seed {meta['seed']}): "
                          "its labels differ, so its types are unknown")
        out[sh] = {lb: str(shape.params[k]) for lb, k in keys.items() if lb in stored}
    return out, f"the generator's {', '.join(keys.values())}"


@dataclass
class TypeIndex:
    """Training parts' codes and types, per typed label: a code is typed as its nearest."""
    codes: dict[str, np.ndarray]
    types: dict[str, list[str]]
    shape_types: dict[int, dict[str, str]]
    owners: dict[str, list[int]]  # the training shape each code's part belongs to

    def left_out_types(self) -> dict[int, dict[str, str]]:
        """Each training shape's parts typed as their nearest *other* training part: the
        reference typed with the same errors as a new part, so that its shares compare like for
        like with a sampler's (typed as made, a training part is always its own nearest)."""
        out: dict[int, dict[str, str]] = {}
        for lb, c in self.codes.items():
            d = cdist(c, c)  # [n, n]: no [n, n, D] broadcast, which grows with the data
            np.fill_diagonal(d, np.inf)
            for sh, j in zip(self.owners[lb], d.argmin(1)):
                out.setdefault(sh, {})[lb] = self.types[lb][int(j)]
        return out

    def type_of(self, label: str, latent: np.ndarray) -> str | None:
        if label not in self.codes:
            return None
        d = np.linalg.norm(self.codes[label] - np.asarray(latent, np.float32)[None], axis=1)
        return self.types[label][int(d.argmin())]

    def types_of(self, parts: Iterable[tuple[str, np.ndarray]]) -> dict[str, str]:
        """{label: type} of one shape's (label, code) parts; untyped labels left out."""
        return {lb: t for lb, z in parts if (t := self.type_of(lb, z)) is not None}


@torch.no_grad()
def label_codes(models, ds, shapes: Sequence[int], label: str, batch: int = 64
                ) -> tuple[np.ndarray, np.ndarray]:
    """(part indices, PCN codes [n, D]) of ``shapes``' parts of ``label``, encoded in batches."""
    idx = np.array([p for sh in shapes for p in ds.parts_of_shape(int(sh))
                    if ds.label_name(p) == label], dtype=np.int64)
    if not len(idx):
        return idx, np.zeros((0, 0), np.float32)
    return idx, torch.cat([pipeline.encode(models, ds.part_grids(idx[j:j + batch]))
                           for j in range(0, len(idx), batch)]).numpy()


def type_index(models, ds, shape_types: dict[int, dict[str, str]]) -> TypeIndex:
    """Encode every training part of a typed label with the bundle's PCN encoder."""
    labels = sorted({lb for t in shape_types.values() for lb in t})
    codes, types, owners = {}, {}, {}
    for lb in labels:
        idx, z = label_codes(models, ds, ds.train_shapes, lb)
        if not len(idx):
            continue
        codes[lb] = z
        owners[lb] = [int(ds.shape_index[p]) for p in idx]
        types[lb] = [shape_types[sh][lb] for sh in owners[lb]]
    return TypeIndex(codes, types, shape_types, owners)


def typing_accuracy(models, ds, index: TypeIndex, shapes: Sequence[int]) -> dict[str, float]:
    """Per label, the share (%) of ``shapes``' own parts (held out: the test split) that the
    index types as the generator made them: how far its figures can be trusted (a chair's
    support legs are basic legs with thin bars, so some are typed basic)."""
    out = {}
    for lb in index.codes:
        idx, z = label_codes(models, ds, shapes, lb)
        if not len(idx):
            continue
        right = [index.type_of(lb, zi) == index.shape_types[int(ds.shape_index[p])][lb]
                 for zi, p in zip(z, idx)]
        out[lb] = 100 * float(np.mean(right))
    return out


def _shares(types: Sequence[str]) -> dict[str, float]:
    c = Counter(types)
    return {t: 100 * c[t] / len(types) for t in sorted(c)} if types else {}


def _same_type_pct(shapes: Sequence[dict[str, str]], nearest: Sequence[dict[str, str]],
                   label: str) -> tuple[float | None, int]:
    pairs = [(a[label], b[label]) for a, b in zip(shapes, nearest) if label in a and label in b]
    return (100 * float(np.mean([a == b for a, b in pairs])) if pairs else None), len(pairs)


Box = tuple[str, np.ndarray, np.ndarray]  # (label, lower corner, upper corner) of one part


def box_shares(boxes: Sequence[Box]) -> dict[str, np.ndarray]:
    """{label: the part's box sides (x, y, z) as shares of the whole shape's box}."""
    lo = np.min([b[1] for b in boxes], 0)
    size = np.maximum(np.max([b[2] for b in boxes], 0) - lo, 1e-12)
    return {lb: (np.asarray(hi) - np.asarray(a)) / size for lb, a, hi in boxes}


def mesh_boxes(parts: Iterable[tuple[str, np.ndarray]]) -> tuple[Box, ...]:
    """Boxes of (label, verts) parts."""
    return tuple((lb, np.asarray(v).min(0), np.asarray(v).max(0)) for lb, v in parts)


def _mean_shares(types: Sequence[dict[str, str]], shares: Sequence[dict[str, np.ndarray]],
                 label: str) -> dict[str, list[float]]:
    by: dict[str, list[np.ndarray]] = {}
    for t, s in zip(types, shares):
        if label in t and label in s:
            by.setdefault(t[label], []).append(s[label])
    return {k: np.mean(v, 0).tolist() for k, v in sorted(by.items())}


def type_figures(synth: Sequence[dict[str, str]], synth_nearest: Sequence[dict[str, str]],
                 train: Sequence[dict[str, str]], train_nearest: Sequence[dict[str, str]],
                 synth_boxes: Sequence[dict[str, np.ndarray]] = (),
                 train_boxes: Sequence[dict[str, np.ndarray]] = ()) -> dict:
    """Per label: type shares (%) of the synthesized shapes and of the training shapes, their
    total variation distance (half the L1 distance of the shares, in points: 0 same mix,
    100 disjoint), and the share of shapes whose nearest test shape has the same type of that
    part, for both. ``*_nearest[i]`` is the types of shape i's nearest test shape.
    ``*_boxes[i]``: shape i's ``box_shares``; given, each type's mean box sides are added."""
    out = {}
    for lb in sorted({lb for t in train for lb in t}):
        s = _shares([t[lb] for t in synth if lb in t])
        r = _shares([t[lb] for t in train if lb in t])
        same, n_same = _same_type_pct(synth, synth_nearest, lb)
        same_r, _ = _same_type_pct(train, train_nearest, lb)
        out[lb] = {"shares": s, "training_shares": r, "typed": sum(lb in t for t in synth),
                   "tv_pct": 0.5 * sum(abs(s.get(k, 0.0) - r.get(k, 0.0)) for k in {*s, *r}),
                   "same_type_nearest_pct": same, "training_same_type_nearest_pct": same_r,
                   "pairs": n_same}
        if len(synth_boxes) and len(train_boxes):
            out[lb]["box"] = _mean_shares(synth, synth_boxes, lb)
            out[lb]["training_box"] = _mean_shares(train, train_boxes, lb)
    return out


@dataclass
class SynthesisTyping:
    """What typing the evaluation's syntheses needs: the index, and the types of the test
    shapes and of the training shapes with their nearest test shapes' types."""
    index: TypeIndex
    test_types: list[dict[str, str]]           # per test shape scored against (as made)
    train_types: list[dict[str, str]]          # per training shape, typed left out
    train_nearest_types: list[dict[str, str]]  # the nearest test shape's, per training shape
    train_boxes: list[dict[str, np.ndarray]]   # box_shares, per training shape
    accuracy: dict[str, float]                 # typing_accuracy on the test shapes' parts

    def figures(self, codes: Sequence[Sequence[tuple[str, np.ndarray]]],
                boxes: Sequence[Sequence[Box]], nearest: Sequence[int]) -> dict:
        """``type_figures`` of synthesized shapes given by their parts' (label, code), their
        parts' boxes and the index of each one's nearest test shape."""
        if not len(codes) == len(boxes) == len(nearest):
            raise ValueError(f"{len(codes)} shapes, {len(boxes)} with boxes, but "
                             f"{len(nearest)} nearest test shapes")
        return type_figures([self.index.types_of(c) for c in codes],
                            [self.test_types[int(i)] for i in nearest],
                            self.train_types, self.train_nearest_types,
                            [box_shares(b) for b in boxes], self.train_boxes)


def synthesis_typing(models, ds, test_shapes: Sequence[int], train_nearest: Sequence[int],
                     shape_types: dict[int, dict[str, str]]) -> SynthesisTyping:
    """``train_nearest[i]``: index (into ``test_shapes``) of training shape i's nearest. The
    training shapes, the reference, are typed as the syntheses are (their parts' nearest other
    training part); the test shapes they are compared with keep the generator's types."""
    index = type_index(models, ds, shape_types)
    test_types = [shape_types[int(s)] for s in test_shapes]
    left_out = index.left_out_types()  # typed as a sampler's parts are: see left_out_types
    train_types = [left_out.get(int(s), {}) for s in ds.train_shapes]
    train_boxes = [box_shares(mesh_boxes((ds.label_name(p), ds.part_mesh(p)[0])
                                         for p in ds.parts_of_shape(int(s))))
                   for s in ds.train_shapes]
    return SynthesisTyping(index, test_types, train_types,
                           [test_types[int(i)] for i in train_nearest], train_boxes,
                           typing_accuracy(models, ds, index, test_shapes))
