"""`python -m diverse_parts generate|reroll`: batch synthesis and part rerolls into files.

generate (out folder, shape k named ``<category>_<kkkk>``):
    <name>.obj/.mtl, <name>.glb   the shape at the origin (the exporters' default Y-up axes)
    <name>.png                    a Workbench render
    <name>.npz                    exact part geometry (verts, faces, labels), used on resume
    <name>.json                   the record, written last: parameters and each file's sha256
    shapes.blend, contact.png     every shape of the run (one collection each, laid out by k)
With ``--shard I/N`` only shapes k with k % N == I are made and the two run-wide files are
``shapes-I-of-N.blend`` / ``contact-I-of-N.png``. Shape k's seed depends only on (seed, k), so
N shards together give the same per-shape files (identical .obj/.glb bytes) as one run, and
their .blend files together hold the same collections with the same mesh data.
A shape whose record lists files that all exist with the recorded hashes, made with the same
parameters and weights (the bundle's fingerprint), is skipped (resume);
every file is written under a temporary name and renamed, so no partial file looks complete.

reroll: for every assembly in the .blend (a collection with mesh objects directly in it; a
part's label is its ``dp_label`` property, else its name without ``.001``), n variants of the
part named by --part (object name or label). Variant j of every assembly goes to
``<out>/<stem>_<part>_<j>.blend`` (j = 1..n): the input file with only that part object's mesh
data replaced; every other object and datablock is left exactly as it was.
"""
from __future__ import annotations

import argparse
import contextlib
import hashlib
import json
import math
import os
import shutil
import sys
import tempfile
from pathlib import Path
from typing import Iterable

EXIT_USAGE = 2


class CLIError(Exception):
    """A bad request; printed as one line, exit status 1 (2 for usage errors)."""

    def __init__(self, msg: str, code: int = 1):
        super().__init__(msg)
        self.code = code


# ---- shared helpers ------------------------------------------------------------------------

def sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def writable_dir(path: Path) -> Path:
    """Create ``path`` if needed and prove a file can be written there (root ignores modes)."""
    try:
        path.mkdir(parents=True, exist_ok=True)
        fd, probe = tempfile.mkstemp(prefix=".write-test-", dir=path)
        os.close(fd)
        os.unlink(probe)
    except OSError as exc:
        raise CLIError(f"cannot write to the output folder {str(path)!r}: "
                       f"{exc.strerror or exc}") from None
    return path


def parse_shard(text: str | None) -> tuple[int, int]:
    if text is None:
        return 0, 1
    try:
        i, n = (int(v) for v in text.split("/"))
    except ValueError:
        raise CLIError(f"--shard must look like I/N (e.g. 0/4), got {text!r}", EXIT_USAGE
                       ) from None
    if n < 1 or not 0 <= i < n:
        raise CLIError(f"--shard I/N needs N >= 1 and 0 <= I < N, got {text!r}", EXIT_USAGE)
    return i, n


def progress(items: list, desc: str) -> Iterable:
    try:
        from tqdm import tqdm
    except ImportError:  # Blender's own Python may lack tqdm: plain lines instead
        def plain():
            for i, item in enumerate(items):
                print(f"{desc}: {i + 1}/{len(items)}", file=sys.stderr, flush=True)
                yield item
        return plain()
    return tqdm(items, desc=desc, unit="shape", file=sys.stderr)


@contextlib.contextmanager
def quiet():
    """Blender's exporters and renderer log every step to stdout (fd 1); keep the progress
    bar readable by sending that to /dev/null for the call (errors still raise)."""
    sys.stdout.flush()
    saved = os.dup(1)
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(devnull, 1)
        yield
    finally:
        sys.stdout.flush()
        os.dup2(saved, 1)
        os.close(saved)
        os.close(devnull)


def save_blend(path: Path) -> None:
    import bpy

    tmp = path.with_name(f".{path.stem}.partial.blend")
    with quiet():
        bpy.ops.wm.save_as_mainfile(filepath=str(tmp), copy=True, check_existing=False)
    os.replace(tmp, path)


def label_rgb(label: str) -> tuple[float, float, float]:
    """The colour of the label's material (renders match the .blend)."""
    from .render import label_color

    return label_color(label)


# ---- generate ------------------------------------------------------------------------------

def _generate_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m diverse_parts generate",
                                description="Synthesize shapes part by part into files.")
    p.add_argument("--category", required=True)
    p.add_argument("--model", default="cimle")
    p.add_argument("--count", type=int, default=1)
    p.add_argument("--iterations", type=int, default=None,
                   help="rounds after the first part (default: typical part count - 1)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--resolution", type=int, default=64, choices=(64, 128))
    p.add_argument("--retries", type=int, default=2,
                   help="grow a shape again, up to this many times, while a part is left off "
                        "the rest (default 2; 0: never)")
    p.add_argument("--choose-from", type=int, default=1, metavar="N",
                   help="each round shows N suggestions and keeps one at random, as an artist "
                        "picking among the sidebar's would (default 1: the round's first pick, "
                        "an ordinary sample of the model)")
    p.add_argument("--pool", type=int, default=1, metavar="F",
                   help="grow F x --count shapes and keep the --count that differ most from "
                        "each other, among those grown whole: a batch without near-duplicates "
                        "(default 1: keep every shape grown; more cannot be split with --shard)")
    p.add_argument("--no-snap", dest="snap", action="store_const", const=False, default=None,
                   help="leave each part where the model put it, not snapped into contact "
                        "(default: the add-on's Snap Into Contact preference, on)")
    p.add_argument("--fixed-placement", dest="vary_placement", action="store_const",
                   const=False, default=None,
                   help="every part where the placement head says, with no placement draws "
                        "(default: the add-on's Vary Placement preference, on)")
    p.add_argument("--shard", default=None, help="I/N: only shapes k with k %% N == I")
    p.add_argument("--out", required=True, type=Path)
    return p


def shape_record(out: Path, name: str, params: dict) -> dict | None:
    """The shape's record if all its files exist with their recorded hashes and the
    parameters match this run; None means (re)make the shape."""
    try:
        rec = json.loads((out / f"{name}.json").read_text())
        if rec.get("params") != params:
            return None
        if all(sha256(out / f) == h for f, h in rec["files"].items()):
            return rec
    except (OSError, ValueError, KeyError, TypeError, AttributeError):
        pass
    return None


def write_shape_files(out: Path, name: str, coll, parts: list, params: dict,
                      faults: list[str] | None = None, grown_as: int | None = None) -> None:
    """OBJ, GLB, PNG and NPZ of one shape (objects at the origin), then the record (with
    ``faults``: what may look wrong, ``SynthesizedShape.faults``; ``grown_as``: the rank in
    its ``--pool`` it was grown as)."""
    import bpy
    import numpy as np

    from .render import render_contact_sheet

    tmp = Path(tempfile.mkdtemp(prefix=f".partial-{name}-", dir=out))
    try:
        for o in bpy.context.view_layer.objects:
            o.select_set(False)
        for o in coll.objects:
            o.select_set(True)
        bpy.context.view_layer.objects.active = coll.objects[0]
        with quiet():
            bpy.ops.wm.obj_export(filepath=str(tmp / f"{name}.obj"),
                                  export_selected_objects=True, export_materials=True,
                                  export_uv=False)
            bpy.ops.export_scene.gltf(filepath=str(tmp / f"{name}.glb"), export_format="GLB",
                                      use_selection=True)
            render_contact_sheet([parts], tmp / f"{name}.png", cols=1, tile=256,
                                 color=label_rgb)
        np.savez(tmp / f"{name}.npz", labels=np.array([p[2] for p in parts]),
                 **{f"verts_{i}": p[0] for i, p in enumerate(parts)},
                 **{f"faces_{i}": p[1] for i, p in enumerate(parts)})
        files = {}
        for f in sorted(tmp.iterdir()):
            files[f.name] = sha256(f)
            os.replace(f, out / f.name)
        rec = {"name": name, "params": params, "labels": [p[2] for p in parts],
               "files": files, "faults": list(faults or []),
               **({"grown_as": int(grown_as)} if grown_as is not None else {})}
        (tmp / f"{name}.json").write_text(json.dumps(rec, indent=1, sort_keys=True))
        os.replace(tmp / f"{name}.json", out / f"{name}.json")   # last: marks it complete
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def load_parts(out: Path, name: str) -> list:
    import numpy as np

    with np.load(out / f"{name}.npz") as z:
        labels = [str(v) for v in z["labels"]]
        return [(z[f"verts_{i}"], z[f"faces_{i}"], lb) for i, lb in enumerate(labels)]


def generate(argv: list[str]) -> int:
    args = _generate_parser().parse_args(argv)
    shard_i, shard_n = parse_shard(args.shard)
    if args.count < 1:
        raise CLIError(f"--count must be at least 1, got {args.count}", EXIT_USAGE)
    if args.iterations is not None and args.iterations < 0:
        raise CLIError(f"--iterations must be >= 0, got {args.iterations}", EXIT_USAGE)
    if args.retries < 0:
        raise CLIError(f"--retries must be >= 0, got {args.retries}", EXIT_USAGE)
    from .engine.pipeline import MAX_N

    if not 1 <= args.choose_from <= MAX_N:
        raise CLIError(f"--choose-from must be 1..{MAX_N}, got {args.choose_from}", EXIT_USAGE)
    from .engine.spread import MAX_POOL

    if not 1 <= args.pool <= MAX_POOL:
        raise CLIError(f"--pool must be 1..{MAX_POOL}, got {args.pool}", EXIT_USAGE)
    if args.pool > 1 and shard_n > 1:
        raise CLIError("--pool keeps a spread of the whole batch, so it cannot be split with "
                       "--shard", EXIT_USAGE)
    import bpy

    from . import api

    # unknown category / no weights: raises; None options read the add-on's preferences
    sess = api.session(args.category, args.snap, args.vary_placement)
    api.check_model(sess, args.model)
    out = writable_dir(args.out)
    iterations = api.typical_parts(sess) - 1 if args.iterations is None else args.iterations
    bpy.ops.wm.read_factory_settings(use_empty=True)   # the file holds only these shapes
    scene = bpy.context.scene
    todo = [k for k in range(args.count) if k % shard_n == shard_i]
    names, sheet, made, skipped = [], [], 0, 0
    faulty: list[str] = []  # "chair_0003 (legs off the rest)"

    def params_of(k: int) -> dict:  # what a shape's files were made with (resume checks it)
        # the weights and the session's options too: a folder resumed after the bundle changed
        # (an update of the add-on, another $DIVERSE_PARTS_WEIGHTS) or with snap or placement
        # draws switched is made again, not finished with other shapes
        return {"category": args.category, "model": args.model, "seed": args.seed,
                "weights": sess.fingerprint, **sess.shape_options(),  # snap, placement draws
                "k": k, "iterations": iterations, "resolution": args.resolution,
                "retries": args.retries,
                **({"choose_from": args.choose_from} if args.choose_from != 1 else {}),
                **({"pool": args.pool, "count": args.count} if args.pool != 1 else {})}

    def grow(j: int):
        return api.synthesize_shape(sess, j, args.model, iterations, args.seed,
                                    args.resolution, args.retries, args.choose_from)

    kept: dict[int, tuple[int, object]] = {}  # --pool: shape k -> (its rank grown, the shape)
    if args.pool > 1 and any(shape_record(out, f"{args.category}_{k:04d}", params_of(k)) is None
                             for k in todo):  # the spread needs every shape of the pool again
        grown = [grow(j) for j in progress(range(args.count * args.pool),
                                           f"{args.category} pool of {args.count * args.pool}")]
        kept = {k: (j, grown[j]) for k, j in enumerate(api.pool_shapes(grown, args.count))}
    for k in progress(todo, f"{args.category} shapes"):
        name = f"{args.category}_{k:04d}"
        params = params_of(k)
        rec = shape_record(out, name, params)
        j = k
        if rec is not None:
            parts, skipped = load_parts(out, name), skipped + 1
            faults = list(rec.get("faults") or [])
            j = int(rec.get("grown_as", k))
        else:
            j, shape = kept[k] if kept else (k, grow(k))
            parts = [(p.verts, p.faces, p.label) for p in shape.parts]
            faults = shape.faults()
        coll = api.shape_collection(name, parts, scene.collection, args.category,
                                    faults=faults, seed=args.seed, model=args.model, index=k,
                                    **({"grown_as": j} if args.pool > 1 else {}))
        if faults:
            faulty.append(f"{name} ({', '.join(faults)})")
        if rec is None:
            write_shape_files(out, name, coll, parts, params, faults,
                              grown_as=j if args.pool > 1 else None)
            made += 1
        api.place_collection(coll, api.layout_offset(k))
        names.append(name)
        sheet.append(parts)
    suffix = "" if shard_n == 1 else f"-{shard_i}-of-{shard_n}"
    from .render import render_contact_sheet

    if sheet:
        with quiet():
            render_contact_sheet(sheet, out / f"contact{suffix}.png", cols=math.ceil(
                math.sqrt(len(sheet))), tile=256, names=names, color=label_rgb)
    save_blend(out / f"shapes{suffix}.blend")
    print(f"generate: {made} shapes made, {skipped} already complete; "
          f"{out / f'shapes{suffix}.blend'}, {out / f'contact{suffix}.png'}")
    if faulty:  # what the regrowths did not mend: the artist decides (reroll the part)
        print(f"generate: {len(faulty)} shape{'s' if len(faulty) != 1 else ''} may look wrong "
              f"after {args.retries} regrowth{'s' if args.retries != 1 else ''}: "
              + "; ".join(faulty))
    return 0


# ---- reroll --------------------------------------------------------------------------------

def _reroll_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m diverse_parts reroll",
                                description="Variants of one part of every assembly in a .blend.")
    p.add_argument("--blend", required=True, type=Path)
    p.add_argument("--part", required=True, help="object name or part label, e.g. back")
    p.add_argument("--n", type=int, default=1)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--model", default="cimle")
    p.add_argument("--category", default=None,
                   help="for assemblies whose category cannot be told from their labels")
    p.add_argument("--resolution", type=int, default=64, choices=(64, 128))
    p.add_argument("--out", required=True, type=Path)
    return p


def find_assemblies(skip: Iterable[str]) -> list:
    import bpy

    skip = set(skip)
    return [c for c in sorted(bpy.data.collections, key=lambda c: c.name)
            if c.name not in skip and any(o.type == "MESH" for o in c.objects)]


def reroll(argv: list[str]) -> int:
    args = _reroll_parser().parse_args(argv)
    if not 1 <= args.n <= 64:
        raise CLIError(f"--n must be between 1 and 64, got {args.n}", EXIT_USAGE)
    if not args.blend.is_file():
        raise CLIError(f"no such .blend file: {str(args.blend)!r}")
    import bpy

    from . import api
    from .blender import scene as dp_scene

    try:
        bpy.ops.wm.open_mainfile(filepath=str(args.blend))
    except RuntimeError as exc:
        raise CLIError(f"cannot open {str(args.blend)!r}: {exc}") from None
    assemblies = find_assemblies((dp_scene.SUGGESTIONS, dp_scene.CONTEXT))
    if not assemblies:
        raise CLIError(f"{str(args.blend)!r} holds no assembly (no collection with mesh "
                       f"objects in it)")
    targets, labels_seen = [], set()
    for coll in assemblies:
        objs = api.assembly_objects(coll)
        labels_seen |= {api.part_label(o) for o in objs}
        try:
            targets.append((coll, api.find_part(objs, args.part)))
        except api.AssemblyError as exc:
            if "no part named" not in str(exc):
                raise CLIError(f"{coll.name}: {exc}") from None
    if not targets:
        raise CLIError(f"--part {args.part!r} names no part in the {len(assemblies)} "
                       f"assemblies of {args.blend.name}; labels found: "
                       f"{', '.join(sorted(labels_seen))}")
    out = writable_dir(args.out)
    variants = []
    for i, (coll, obj) in enumerate(progress(targets, f"reroll {args.part}")):
        _, sugs = api.part_variants(coll, obj.name, args.n, api.shape_seed(args.seed, i),
                                    args.model, args.category, args.resolution)
        if len(sugs) < args.n:
            print(f"reroll: {coll.name}: only {len(sugs)} distinct variants; later files keep "
                  f"its {obj.name!r} as it was", file=sys.stderr)
        variants.append((obj, [api.variant_mesh(obj, s) for s in sugs], obj.data))
    stem = args.blend.stem
    written = []
    for j in range(args.n):
        for obj, meshes, original in variants:
            api.assign_part_mesh(obj, meshes[j] if j < len(meshes) else original)
        path = out / f"{stem}_{args.part}_{j + 1}.blend"
        save_blend(path)
        written.append(path)
    print(f"reroll: {len(targets)} assemblies, {args.n} variants of {args.part!r}: "
          + ", ".join(str(p) for p in written))
    return 0


# ---- entry ---------------------------------------------------------------------------------

def run(command, argv: list[str]) -> int:
    """Run a command; expected failures print one clear line and return non-zero."""
    from .engine.assembly import AssemblyError
    from .engine.session import CategoryError
    from .engine.weights import WeightsError
    from .api import DiversePartsError

    prog = command.__name__
    try:
        return command(argv)
    except CLIError as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return exc.code
    except (CategoryError, AssemblyError, WeightsError, DiversePartsError) as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return 1


def generate_main(argv: list[str]) -> int:
    return run(generate, argv)


def reroll_main(argv: list[str]) -> int:
    return run(reroll, argv)
