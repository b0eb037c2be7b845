"""Procedural generators: determinism, closed meshes, touching parts, labels, variety, speed."""

import numpy as np
import pytest
from scipy.spatial import cKDTree

from diverse_parts.engine.meshing import mesh_components
from weights_tools.procedural import CATEGORIES, generate, generate_many
from weights_tools.procedural import primitives as pm
from weights_tools.shapes import LABELS

N_CHECK = 25  # shapes per category for the (slower) per-mesh checks
N_VARIETY = 200


@pytest.fixture(scope="module")
def many():
    return {c: generate_many(c, N_VARIETY, 123) for c in CATEGORIES}


def assert_closed(verts, faces, what):
    assert np.isfinite(verts).all(), what
    assert faces.min() >= 0 and faces.max() < len(verts), what
    # Every directed edge exactly once and its reverse exactly once -> watertight and consistent.
    d = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    key = d[:, 0] * len(verts) + d[:, 1]
    assert len(np.unique(key)) == len(key), f"{what}: repeated directed edge"
    rkey = d[:, 1] * len(verts) + d[:, 0]
    assert np.isin(rkey, key).all(), f"{what}: open or inconsistently oriented edge"
    a, b, c = verts[faces[:, 0]], verts[faces[:, 1]], verts[faces[:, 2]]
    area = np.linalg.norm(np.cross(b - a, c - a), axis=1) / 2
    scale = np.ptp(verts, axis=0).max()
    assert area.min() > 1e-9 * scale ** 2, f"{what}: degenerate triangle"
    lab = mesh_components(verts, faces)[1]
    flab = lab[faces[:, 0]]
    for k in np.unique(lab):
        vol = pm.signed_volume(verts, faces[flab == k])
        assert vol > 0, f"{what}: component {k} has non-positive volume {vol}"


def _surface_samples(verts, faces, n, rng):
    a, b, c = verts[faces[:, 0]], verts[faces[:, 1]], verts[faces[:, 2]]
    area = np.linalg.norm(np.cross(b - a, c - a), axis=1)
    idx = rng.choice(len(faces), n, p=area / area.sum())
    u, v = rng.random((2, n))
    flip = u + v > 1
    u[flip], v[flip] = 1 - u[flip], 1 - v[flip]
    return a[idx] + u[:, None] * (b - a)[idx] + v[:, None] * (c - a)[idx]


def test_primitives_closed():
    meshes = {
        "box": pm.box((0, 0, 0), (1, 2, 3)),
        "cyl": pm.cylinder((0, 0, 0), (1, 1, 2), 0.3, 0.1),
        "tube": pm.sweep_tube(np.c_[np.linspace(0, 3, 8), np.sin(np.linspace(0, 3, 8)), np.zeros(8)], 0.2),
        "slab": pm.slab(pm.superellipse2d(2, 1, 3), (0, 0, 0), (1, 0, 0), (0, 0, 1), 0.5, bevel=0.05),
        "wing": pm.wing_panel([((-3, 0, 0), 1, (0, 1, 0), (0, 0, 1)), ((0, 0, 0), 2, (0, 1, 0), (0, 0, 1)),
                               ((3, 1, 0.3), 0.5, (0, 1, 0), (0, 0, 1))]),
    }
    for name, (v, f) in meshes.items():
        assert_closed(v, f, name)
    # A left-handed frame must still come out outward-oriented.
    v, f = pm.slab(pm.superellipse2d(2, 1, 3), (0, 0, 0), (0, 0, 1), (1, 0, 0), 0.5)
    assert pm.signed_volume(v, f) > 0


@pytest.mark.parametrize("category", CATEGORIES)
def test_deterministic(category):
    a, b = generate(category, 7), generate(category, 7)
    assert a.labels == b.labels and a.params == b.params
    for pa, pb in zip(a.parts, b.parts):
        assert np.array_equal(pa.verts, pb.verts) and np.array_equal(pa.faces, pb.faces)
    assert generate(category, 8).params != a.params
    # Batch results do not depend on the batch size.
    s3, s5 = generate_many(category, 3, 11), generate_many(category, 5, 11)
    assert [s.params for s in s3] == [s.params for s in s5[:3]]
    assert s5[2].name == f"{category}_0002"


def test_unknown_category():
    with pytest.raises(ValueError, match="chair"):
        generate("table", 0)


@pytest.mark.parametrize("category", CATEGORIES)
def test_parts_closed_and_touching(category):
    rng = np.random.default_rng(0)
    for shape in generate_many(category, N_CHECK, 5):
        allv = np.concatenate([p.verts for p in shape.parts])
        tol = 0.01 * np.ptp(allv, axis=0).max()
        samples = []
        for p in shape.parts:
            assert p.verts.dtype == np.float64 and p.faces.dtype == np.int64
            assert 12 <= len(p.faces) <= 6000, (shape.name, p.label, len(p.faces))
            assert_closed(p.verts, p.faces, f"{shape.name}/{p.label}")
            # Sample densely enough (spacing ~ tol) that a small overlap is seen as contact.
            a, b, c = (p.verts[p.faces[:, k]] for k in range(3))
            area = np.linalg.norm(np.cross(b - a, c - a), axis=1).sum() / 2
            n = int(np.clip(2 * area / tol ** 2, 1000, 30000))
            samples.append(np.concatenate([_surface_samples(p.verts, p.faces, n, rng), p.verts]))
        for i, p in enumerate(shape.parts):
            others = np.concatenate([s for j, s in enumerate(samples) if j != i])
            d, _ = cKDTree(others).query(samples[i], k=1)
            assert d.min() <= tol, f"{shape.name}/{p.label} is {d.min():.3f} from the rest (tol {tol:.3f})"


@pytest.mark.parametrize("category", CATEGORIES)
def test_labels_and_variety(category, many):
    shapes = many[category]
    labels = LABELS[category]
    counts = set()
    for s in shapes:
        assert s.category == category
        assert len(set(s.labels)) == len(s.labels)
        assert set(s.labels) <= set(labels)
        assert list(s.labels[:3]) == list(labels[:3])  # required parts, in label order
        counts.add(len(s.parts))
        for v in s.params.values():
            assert isinstance(v, (int, float, str, bool))
    if category == "guitar":
        assert counts == {3}
        keys = {"body_type": 6, "head_type": 2, "head_angle": 2}
    else:
        assert counts == {3, 4}
        keys = ({"leg_type": 4, "seat_type": 2, "back_type": 2, "arm_type": 4} if category == "chair"
                else {"wing_type": 3, "tail_type": 3, "engine_layout": 4})
    for k, n in keys.items():
        assert len({s.params[k] for s in shapes}) == n, k
    optional = sum(len(s.parts) == 4 for s in shapes) / len(shapes)
    if category == "chair":
        assert 0.55 < optional < 0.85
    elif category == "airplane":
        assert 0.6 < optional < 0.9
    assert len({round(s.params["seed"]) for s in shapes}) == len(shapes)


@pytest.mark.parametrize("category", CATEGORIES)
def test_orientation(category):
    for s in generate_many(category, 10, 3):
        parts = {p.label: p.verts for p in s.parts}
        if category == "chair":
            # Back behind the seat (+Y), legs below it.
            assert parts["back"][:, 1].mean() > parts["seat"][:, 1].mean()
            assert parts["legs"][:, 2].mean() < parts["seat"][:, 2].mean()
        elif category == "airplane":
            body = parts["body"]
            assert np.argmin(body[:, 1]) != np.argmax(body[:, 1])
            # Nose at -Y: the tail surfaces are at the +Y end.
            assert parts["tail"][:, 1].mean() > body[:, 1].mean()
            # Wings span X, symmetric about the body's centre plane.
            assert np.ptp(parts["wings"][:, 0]) > 3 * np.ptp(body[:, 0])
            assert abs(parts["wings"][:, 0].max() + parts["wings"][:, 0].min()) < 1e-6
        else:
            allv = np.concatenate(list(parts.values()))
            ext = np.ptp(allv, axis=0)
            assert ext[2] == ext.max() and ext[1] == ext.min()
            assert parts["head"][:, 2].mean() > parts["neck"][:, 2].mean() > parts["body"][:, 2].mean()

