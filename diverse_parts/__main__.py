"""Command line: `python -m diverse_parts bench|demo|generate|reroll ...`."""
from __future__ import annotations

import argparse
import json
import sys


def _bench(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="python -m diverse_parts bench",
                                     description="Engine benchmarks: medians of repeated runs.")
    parser.add_argument("--voxelizer", action="store_true",
                        help="only the voxelizer (50,000 triangles to 64^3)")
    parser.add_argument("--triangles", type=int, default=50_000,
                        help="with --voxelizer: triangles of the test torus")
    parser.add_argument("--category", default="chair")
    parser.add_argument("--n", type=int, default=4)
    parser.add_argument("--resolution", type=int, default=64, choices=(64, 128))
    parser.add_argument("--models", default="", help="comma-separated PSNs (default: all)")
    parser.add_argument("--repeats", type=int, default=None,
                        help="runs per measurement (default 15 voxelizer, 5 suggestions)")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    args = parser.parse_args(argv)
    import torch

    from .engine import benchmark

    if args.voxelizer:
        vox = benchmark.bench_voxelizer(args.triangles, repeats=args.repeats or 15)
        if args.json:
            print(json.dumps({"threads": torch.get_num_threads(), "voxelizer": vox}))
        else:
            print(f"voxelize {vox['triangles']} triangles -> {vox['resolution']}^3: "
                  f"{vox['median_s'] * 1000:.1f} ms median of {vox['repeats']} "
                  f"({torch.get_num_threads()} threads)")
        return 0
    res = benchmark.bench_suggest(args.category, args.n, args.resolution, args.repeats or 5,
                                  [m for m in args.models.split(",") if m] or None)
    if args.json:
        print(json.dumps(res))
        return 0
    print(f"{args.category}: one round of N={res['n']} suggestions at {res['resolution']}^3, "
          f"median of {res['repeats']}, {res['threads']} threads, "
          f"peak RSS {res['peak_rss_mb']:.0f} MB")
    for kind, r in res["models"].items():
        if "error" in r:
            print(f"  {kind:6s} failed: {r['error']}")
            continue
        paper = benchmark.PAPER_GPU_SECONDS.get(kind)
        stages = ", ".join(f"{k} {v * 1000:.0f} ms" for k, v in r["stages_s"].items())
        ref = f"(paper, GPU: ~{paper:.0f} s)" if paper else ""
        print(f"  {kind:6s} {r['end_to_end_s']:.3f} s {ref}  [{stages}]")
    return 0


def _demo(argv: list[str]) -> int:
    # Categories without shipped weights are named and skipped by the demo itself.
    from .demo import main as demo_main

    return demo_main(argv)


def _generate(argv: list[str]) -> int:
    from .cli import generate_main

    return generate_main(argv)


def _reroll(argv: list[str]) -> int:
    from .cli import reroll_main

    return reroll_main(argv)


COMMANDS = {"bench": _bench, "demo": _demo, "generate": _generate, "reroll": _reroll}


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] not in COMMANDS:
        print(f"usage: python -m diverse_parts {{{','.join(COMMANDS)}}} ...", file=sys.stderr)
        return 2
    return COMMANDS[argv[0]](argv[1:])


if __name__ == "__main__":
    sys.exit(main())
