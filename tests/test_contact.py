"""Contact snap (engine/contact.py) on hand-made boxes, and in a real suggestion round."""
import numpy as np
from scipy import ndimage

from diverse_parts.engine.contact import (ContactField, Pieces, attach_pieces, box_grid,
                                          detached_pieces, gap_and_overlap, mesh_pieces, shifted,
                                          snap, surface_cells)
from diverse_parts.engine.meshing import grid_to_mesh
from tests.meshes import cube

R = 64


def shell_grid(v, f):
    """A mesh's solid cells and the cells its surface passes through."""
    return box_grid(v, f, R) | surface_cells(v, f, R)


def meshed(boxes, lo, hi, res=256):
    """One mesh (marching cubes at ``res`` over the shape box) of the union of ``boxes``, as
    the decoder's meshes are: boxes that meet are one connected surface."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    n = np.rint((hi - lo) * res).astype(int)
    axes = [lo[a] + (np.arange(n[a]) + 0.5) / res for a in range(3)]
    x, y, z = np.meshgrid(*axes, indexing="ij")
    occ = np.zeros(x.shape, bool)
    for b_lo, b_hi in boxes:
        occ |= ((x > b_lo[0]) & (x < b_hi[0]) & (y > b_lo[1]) & (y < b_hi[1])
                & (z > b_lo[2]) & (z < b_hi[2]))
    return grid_to_mesh(occ.astype(np.float32), lo, lo + n / res)


def box(lo, hi):
    v, f = cube(size=1.0)
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    return (v + 0.5) * (hi - lo) + lo, f


SEAT = box((-0.3, -0.3, -0.05), (0.3, 0.3, 0.05))


def field():
    return ContactField.of(box_grid(*SEAT, R))


def test_a_part_floating_three_voxels_above_comes_down_to_touch():
    v, f = box((-0.3, 0.2, 0.05 + 3 / R), (0.3, 0.28, 0.45))
    fl = field()
    gap, _ = gap_and_overlap(fl, box_grid(v, f, R))
    assert gap > 2
    got = snap(fl, v, f, max_gap=4, max_overlap=0.1)
    shift = got.shift
    assert got.gap <= 1 and got.detached == 0
    assert shift[2] < 0 and abs(shift[0]) < 1e-9 and abs(shift[1]) < 1e-9
    gap2, ov = gap_and_overlap(fl, box_grid(v + shift, f, R))
    assert gap2 <= 1 and ov <= 0.1


def test_a_leg_broken_in_two_has_one_detached_piece():
    fl = field()
    legs = [box((x - 0.03, y - 0.03, -0.45), (x + 0.03, y + 0.03, -0.05))
            for x in (-0.25, 0.25) for y in (-0.25, 0.25)]
    whole = (np.concatenate([v + 0 for v, _ in legs]),
             np.concatenate([f + 8 * k for k, (_, f) in enumerate(legs)]))
    assert detached_pieces(fl, box_grid(*whole, R)) == 0  # four pieces, each under the seat
    upper = box((0.22, 0.22, -0.2), (0.28, 0.28, -0.05))
    lower = box((0.22, 0.22, -0.45), (0.28, 0.28, -0.3))   # the gap leaves it floating
    v = np.concatenate([legs[0][0], upper[0], lower[0]])
    f = np.concatenate([legs[0][1], upper[1] + 8, lower[1] + 16])
    assert detached_pieces(fl, box_grid(v, f, R)) == 1


def test_touching_far_or_overlapping_parts_stay():
    fl = field()
    touching = box((-0.3, 0.2, 0.05), (0.3, 0.28, 0.45))
    far = box((-0.3, 0.2, 0.2), (0.3, 0.28, 0.45))        # ~10 voxels above
    inside = box((-0.2, -0.2, -0.04), (0.2, 0.2, 0.3))    # already deep in the seat
    for v, f in (touching, far, inside):
        assert not snap(fl, v, f, max_gap=4, max_overlap=0.1).shift.any()
    # an empty assembly snaps nothing
    empty = ContactField.of(np.zeros((R,) * 3, bool))
    assert not snap(empty, *far, max_gap=4, max_overlap=0.1).shift.any()


def test_suggestions_snap_onto_the_seat_and_can_be_told_not_to():
    from diverse_parts.engine.assembly import Assembly, PartMesh
    from diverse_parts.engine.selection import FilterConfig
    from diverse_parts.engine.session import Session

    v, f = cube(size=1.0)
    seat = PartMesh(v * (0.45, 0.42, 0.07) + (0.0, 0.0, -0.02), f, name="seat")
    on, off = Session("chair"), Session("chair", filters=FilterConfig(snap_voxels=0))
    # The snap is the last resort after the refiner; with the v7 refiner no suggestion on this
    # seat needs it (24 rounds), so these rounds place with the head alone, as a bundle
    # without a refiner does.
    on.models.refiner = off.models.refiner = None
    moved_any, rounds = False, 0
    # Better-placed weights need the snap less often (the v4 chair cIMLE: one seed in 12), so
    # look over PSNs and seeds until a suggestion was moved; every round checks the invariants.
    for model, seed in [(m, s) for m in ("mdn", "cimle", "cddpm") for s in range(8)]:
        if moved_any and rounds >= 3:
            break
        rounds += 1
        a = on.suggest(Assembly([seat]), n=4, model=model, seed=seed)
        b = off.suggest(Assembly([seat]), n=4, model=model, seed=seed)
        assert all(s.scores["snap"] == 0 for s in b.suggestions)
        plain = {y.latent.tobytes(): y for y in b.suggestions}
        for x in a.suggestions:
            y = plain.get(x.latent.tobytes())
            if y is not None:  # the same candidate, only moved by the snap
                moved = np.linalg.norm(x.translation - y.translation)
                assert abs(moved - x.scores["snap"]) < 1e-9
                assert moved <= 4 / R * np.sqrt(3) + 1e-9
                moved_any |= moved > 0
        # detached parts are held back behind every touching one (while the round holds fewer
        # than its limit of max(n, 4); past it, one is shown in turn), and parts on the wrong
        # side of the seat (arms under it) behind those
        gaps = [x.scores["gap_voxels"] for x in a.suggestions]
        wrong = [x.scores["misordered"] for x in a.suggestions]
        detached = [g > 1 for g, w in zip(gaps, wrong) if not w]
        assert wrong == sorted(wrong)
        assert a.filter_stats["detached"] >= 4 or detached == sorted(detached), gaps
    assert moved_any


def test_the_demo_guitar_head_sits_on_its_neck():
    """A neck's thin top pools away in the 32^3 assembly the contact filter tests, so no head
    of the demo guitar's head round touches it there. The round must still offer a head right on
    the neck (drawing extra batches only for parts on the wrong side), not trade it for one that
    "touches" at 32^3 beside the neck: session 20's regression, whose head's foot stood 0.29
    (18 voxels at 64^3) off the neck's top."""
    from diverse_parts.api import shape_seed
    from diverse_parts.engine.session import Session

    leaf = Session("guitar").synthesize(iterations=2, branching=1, seed=shape_seed(0, 0),
                                        model="cimle")[0]
    parts = {p.label: p for p in leaf.parts}
    assert {"body", "neck", "head"} <= set(parts)
    neck, head = parts["neck"], parts["head"]
    assert head.scores["gap_voxels"] <= 1 and not head.scores["misordered"]
    neck_top = neck.verts[:, 2].max()
    # the head's mesh starts at the neck's top (within 2 voxels of the 64^3 grid) and rises
    # from it, centred over the neck
    assert abs(head.verts[:, 2].min() - neck_top) <= 2 / R
    assert head.translation[2] > neck.translation[2]
    assert np.linalg.norm(head.translation[:2] - neck.translation[:2]) < head.scale / 4


def test_legs_that_touch_with_one_leg_move_up_until_all_do():
    """The gap snap sees the nearest leg only: with one leg touching and three stopping 3 voxels
    short, the part moves straight up and no leg is left hanging, within the overlap limit."""
    fl = field()
    legs = [box((x - 0.03, y - 0.03, -0.45), (x + 0.03, y + 0.03, -0.05 - (0 if k == 0 else 3) / R))
            for k, (x, y) in enumerate((x, y) for x in (-0.25, 0.25) for y in (-0.25, 0.25))]
    v = np.concatenate([lv for lv, _ in legs])
    f = np.concatenate([lf + 8 * k for k, (_, lf) in enumerate(legs)])
    assert detached_pieces(fl, box_grid(v, f, R)) == 3
    got = snap(fl, v, f, max_gap=4, max_overlap=0.1)
    assert got.detached == 0 and got.gap <= 1
    assert got.shift[2] > 0 and abs(got.shift[:2]).max() == 0 and got.shift[2] <= 4 / R
    moved = box_grid(v + got.shift, f, R)
    assert detached_pieces(fl, moved) == 0 and gap_and_overlap(fl, moved)[1] <= 0.1
    # a limit the move would break leaves the part where it was
    tight = snap(fl, v, f, max_gap=4, max_overlap=0.0)
    assert tight.detached == 3 and not tight.shift.any()


def test_a_bar_thinner_than_a_voxel_keeps_legs_in_one_piece_on_the_shell_grid():
    """A stretcher thinner than a voxel holds no voxel centre: on the solid grid the stub it
    holds up seems to float; the mesh's surface keeps the legs one piece (contact_shell)."""
    fl = field()
    leg = ((-0.28, -0.03, -0.45), (-0.22, 0.03, -0.05))      # touches the seat
    stub = ((0.22, -0.03, -0.45), (0.28, 0.03, -0.30))       # short of it
    bar = ((-0.23, -0.006, -0.410), (0.23, 0.006, -0.402))   # between voxel centres
    v, f = meshed([leg, stub, bar], (-0.3, -0.05, -0.46), (0.3, 0.05, -0.04))
    assert mesh_pieces(v, f, R).n == 1  # one surface
    bv, bf = meshed([bar], (-0.3, -0.05, -0.46), (0.3, 0.05, -0.04))
    assert not box_grid(bv, bf, R).any()
    assert surface_cells(bv, bf, R).sum() >= 0.44 * R  # the bar's length, voxel by voxel
    assert detached_pieces(fl, box_grid(v, f, R)) == 1
    assert detached_pieces(fl, mesh_pieces(v, f, R)) == 0
    assert snap(fl, v, f, max_gap=4, max_overlap=0.1).detached == 1
    assert snap(fl, v, f, max_gap=4, max_overlap=0.1, shell=True).detached == 0
    # a stub with nothing holding it up still floats on the shell grid
    v2, f2 = meshed([leg, stub], (-0.3, -0.05, -0.46), (0.3, 0.05, -0.04))
    assert mesh_pieces(v2, f2, R).n == 2
    assert snap(fl, v2, f2, max_gap=4, max_overlap=0.1, shell=True).detached == 1


def test_a_gap_under_a_voxel_leaves_two_pieces_on_the_shell_grid():
    """An arm's rest stopping 0.8 voxel above its post: their cells are 26-adjacent, on the
    solid grid and on the surface's cells, yet the surface leaves them apart; the rest,
    touching nothing else, is detached (the demo's chair_0002 showed one)."""
    fl = field()
    top = 0.197  # the post's top cell is the one under the rest's bottom cell
    post = box((0.2, -0.03, 0.05), (0.26, 0.03, top))         # stands on the seat
    rest = box((0.2, -0.2, top + 0.8 / R), (0.26, 0.2, 0.24))
    v = np.concatenate([post[0], rest[0]])
    f = np.concatenate([post[1], rest[1] + 8])
    assert detached_pieces(fl, box_grid(v, f, R)) == 0
    assert detached_pieces(fl, shell_grid(v, f)) == 0
    assert mesh_pieces(v, f, R).n == 2
    assert snap(fl, v, f, max_gap=4, max_overlap=0.1, shell=True).detached == 1
    # the same rest on its post, one surface, is one piece
    v1, f1 = meshed([((0.2, -0.03, 0.05), (0.26, 0.03, 0.21)),
                     ((0.2, -0.2, 0.2), (0.26, 0.2, 0.24))], (0.15, -0.25, 0.0), (0.3, 0.25, 0.3))
    assert snap(fl, v1, f1, max_gap=4, max_overlap=0.1, shell=True).detached == 0


def test_on_the_shell_grid_the_gap_is_still_measured_on_the_solid_grid():
    """The shell only counts pieces: a back whose surface cells touch the seat while its solid
    cells stop two voxels short still comes down, as the positioning check judges solid cells."""
    fl = field()
    bottom = 35.9 / R - 0.5  # surface cell 35 touches the seat's top cell 34; solid starts at 36
    v, f = box((-0.3, 0.2, bottom), (0.3, 0.28, 0.45))
    assert gap_and_overlap(fl, shell_grid(v, f))[0] <= 1
    assert gap_and_overlap(fl, box_grid(v, f, R))[0] == 2
    got = snap(fl, v, f, max_gap=4, max_overlap=0.1, shell=True)
    assert got.shift[2] < 0 and got.gap <= 1 and got.detached == 0
    gap, ov = gap_and_overlap(fl, box_grid(v + got.shift, f, R))
    assert gap <= 1 and ov <= 0.1


def test_attaching_pieces_on_the_shell_grid_makes_the_solid_grid_touch():
    """Surface cells only join pieces: a move that brings them, and not the part's solid
    cells, to the assembly would leave a part the positioning check calls not touching."""
    fl = field()
    top = int(np.argwhere(fl.grid)[:, 2].max())  # the seat's top cell
    solid = np.zeros_like(fl.grid)
    solid[28:37, 28:37, top + 4:top + 7] = True  # a slab 3 voxels above the seat
    shell = solid.copy()
    shell[28:37, 28:37, top + 3] = True           # its underside's surface cells
    cells = np.argwhere(shell)
    ps = Pieces(np.concatenate([np.argwhere(solid), cells]),
                np.r_[np.full(int(solid.sum()), -1), np.zeros(len(cells), int)],
                np.r_[np.ones(int(solid.sum()), bool), np.zeros(len(cells), bool)], 1)
    assert detached_pieces(fl, ps) == 1
    k, left = attach_pieces(fl, ps, 4, 0.1, 1)
    assert left == 0 and gap_and_overlap(fl, shifted(solid, k))[0] <= 1
    # judged on all its cells, the first move that lets the surface cells touch is taken
    k_all, _ = attach_pieces(fl, shell, 4, 0.1, 1)
    assert gap_and_overlap(fl, shifted(solid, k_all))[0] > 1
