"""Which labels an automatically synthesized shape grows into.

Without a plan, each synthesis round takes whatever label the PSN's first usable candidate has,
so a 3-part chair can come out as seat + back + arms with no legs (9 of 40 chair syntheses did,
session 8). The plan draws the shape's whole label set first, from how often each label occurs
in the training split, and the rounds then grow exactly those labels, each round taking
whichever missing one the PSN's candidates offer.
"""
from __future__ import annotations

from itertools import combinations
from typing import Mapping, Sequence

import numpy as np


def label_set(start: str, size: int, frequency: Mapping[str, float],
              rng: np.random.Generator) -> tuple[str, ...]:
    """``size`` labels including ``start``, drawn with probability proportional to
    prod_{l in S} p_l * prod_{l not in S} (1 - p_l): each label present independently with its
    training-split frequency ``p_l``, conditioned on the set's size and on holding ``start``.

    ``size`` is clipped to [1, number of labels]. Labels keep ``frequency``'s order.
    """
    labels = list(frequency)
    if start not in frequency:
        raise KeyError(f"label {start!r} has no frequency (labels: {', '.join(labels)})")
    size = int(min(max(size, 1), len(labels)))
    p = {lb: float(np.clip(frequency[lb], 0.0, 1.0)) for lb in labels}
    others = [lb for lb in labels if lb != start]
    sets = [frozenset((start,) + c) for c in combinations(others, size - 1)]
    # A label every training shape has (p = 1) left out, or one none has (p = 0) put in, would
    # zero a set's weight; when the size forces that, the sets with fewest such breaks remain.
    breaks = np.array([sum((p[lb] == 1.0 and lb not in s) or (p[lb] == 0.0 and lb in s)
                           for lb in labels) for s in sets])
    w = np.array([np.prod([p[lb] if lb in s else 1.0 - p[lb] for lb in labels
                           if p[lb] not in (0.0, 1.0)]) for s in sets])
    w = np.where(breaks == breaks.min(), w, 0.0)
    chosen = sets[int(rng.choice(len(sets), p=w / w.sum()))]
    return tuple(lb for lb in labels if lb in chosen)


def missing(plan: Sequence[str], present: set[str]) -> tuple[str, ...]:
    """The plan's labels the shape still lacks, in plan order (empty when it has them all).

    A round asks for any of them, not one drawn in advance: the PSN's candidates then choose
    the order (legs or a back on a bare seat, not arms; wings before engines)."""
    return tuple(lb for lb in plan if lb not in present)


def frequency_of(manifest: Mapping) -> dict[str, float] | None:
    """The bundle's training-split label frequencies, or None for bundles exported before they
    were recorded (synthesis then lets each round pick any missing label, as before)."""
    freq = (manifest.get("dataset") or {}).get("label_frequency")
    labels = manifest.get("labels")
    if not freq or not labels or set(freq) != set(labels):
        return None
    return {lb: float(freq[lb]) for lb in labels}
