"""`python -m diverse_parts demo`: a few shapes per category with shipped weights, synthesized
part by part (automated selection), saved as out/demo/demo.blend with a contact sheet
out/demo/demo.png. Categories without weights are named and skipped."""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

CATEGORIES = ("chair", "airplane", "guitar")


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m diverse_parts demo",
                                description="A short headless generation demo.")
    p.add_argument("--count", type=int, default=3, help="shapes per category (default 3)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--model", default="cimle")
    p.add_argument("--out", type=Path, default=Path("out/demo"))
    return p


def main(argv: list[str]) -> int:
    args = _parser().parse_args(argv)
    from .cli import CLIError, quiet, run, save_blend, label_rgb, writable_dir

    def demo(_argv) -> int:
        import bpy

        from . import api
        from .blender.scene import part_from_object
        from .blender.preferences import session_options
        from .engine.session import available_categories, weights_dirs
        from .render import render_contact_sheet

        extra = session_options()["weights_dir"] or None   # $DIVERSE_PARTS_WEIGHTS first
        have = [c for c in CATEGORIES if c in available_categories(extra)]
        where = " or ".join(str(d) for d in weights_dirs(extra))
        for c in CATEGORIES:
            if c not in have:
                print(f"demo: no weights for {c} (looked in {where}); skipping {c}",
                      file=sys.stderr)
        if not have:
            raise CLIError("no category has weights; train and export them first "
                           "(python -m weights_tools train ... / export ...)")
        out = writable_dir(args.out)
        bpy.ops.wm.read_factory_settings(use_empty=True)
        scene = bpy.context.scene
        shapes, names = [], []
        for row, category in enumerate(have):
            t0 = time.perf_counter()
            parent = bpy.data.collections.new(f"Demo {category}")
            scene.collection.children.link(parent)
            colls = api.generate_shapes(category, args.model, args.count, seed=args.seed,
                                        collection=parent)
            depsgraph = bpy.context.evaluated_depsgraph_get()
            for k, coll in enumerate(colls):
                api.place_collection(coll, (k * 1.5, -row * 1.5, 0.0))
                shapes.append([(p.verts, p.faces, p.label) for p in
                               (part_from_object(o, depsgraph) for o in coll.objects)])
                names.append(f"{coll.name} ({len(coll.objects)} parts)")
            print(f"demo: {len(colls)} {category} shapes in {time.perf_counter() - t0:.1f} s",
                  flush=True)
        blend, png = out / "demo.blend", out / "demo.png"
        save_blend(blend)
        with quiet():
            render_contact_sheet(shapes, png, cols=args.count, tile=256, names=names,
                                 color=label_rgb)
        print(f"demo: wrote {blend.resolve()} and {png.resolve()}")
        return 0

    demo.__name__ = "demo"
    return run(demo, argv)
