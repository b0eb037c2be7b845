"""The evaluation's section of ``docs/RESULTS.md``: tables with the paper's numbers beside ours,
the conventions, the targets of issue 8 checked, and the run time. Rendered from ``evaluate``'s
result dict alone (the rules it used travel in ``r["rules"]``), so a saved JSON re-renders."""
from __future__ import annotations

import math
import os
from pathlib import Path

import numpy as np

PAPER_DIVERSITY = {"mdn": (27.19, 33.87, 22.01), "cgan": (7.546, 6.762, 4.823),
                   "cimle": (40.20, 47.33, 27.83), "cddpm": (38.12, 40.90, 22.53)}
PAPER_COUNTS = {  # (VD, SD, VQ, PQ), human-judged
    "chair": {"cimle": (3.11, 2.91, 2.82, 3.09), "cddpm": (3.07, 1.92, 3.70, 3.84)},  # PML chairs
    "airplane": {"cimle": (3.11, 2.28, 2.72, 3.22), "cddpm": (2.51, 1.76, 3.10, 3.51)},
    "guitar": {"cimle": (3.42, 1.92, 2.77, 2.95), "cddpm": (2.21, 1.49, 3.18, 3.65)},
}
PAPER_SYNTH = {  # (COV %, MMD x 10^3, JSD x 10^2); chair: PML chairs (our data is procedural)
    "chair": {"IM-NET": (52, 9.241, 5.299), "PQ-NET": (49, 7.865, 3.816),
              "cimle": (55, 7.654, 2.869), "cddpm": (53, 8.032, 3.081)},
    "airplane": {"IM-NET": (48, 4.909, 6.147), "PQ-NET": (45, 4.889, 6.851),
                 "cimle": (52, 5.054, 6.098), "cddpm": (54, 4.713, 5.722)},
    "guitar": {"IM-NET": (41, 2.213, 3.178), "PQ-NET": (42, 2.022, 3.224),
               "cimle": (53, 1.756, 2.583), "cddpm": (49, 1.829, 2.703)},
}
TARGET_COV = 55.0
TARGET_PQ = 3.5
TARGET_SD_CIMLE = 2.0
TARGET_MINUTES = 20.0  # the paper's tables of one category, on this machine
# what a block grown from other initial parts than the prior's says under its synthesis table
def choice_note(choose: int) -> str:
    """How each synthesis round's part was chosen (``--synthesis-choose``)."""
    if choose <= 1:
        return (" Each round keeps its first pick, an ordinary sample of the PSN (the first of "
                "its farthest-point suggestions).")
    return (f" Each round shows {choose} suggestions (farthest-point, as the sidebar does) and "
            f"keeps one at random (`--synthesis-choose {choose}`), the paper's randomized "
            "choice.")


def pool_note(pool: int) -> str:
    """How the scored shapes were chosen from those grown (``--synthesis-pool``)."""
    if pool <= 1:
        return ""
    return (f" Every method grows {pool} times as many shapes as it is scored on and keeps the "
            "farthest-first spread of them by CD on 512 points, from their medoid, taken among "
            "the PSNs' shapes grown whole (no part off or unlike any real one) "
            f"(`--synthesis-pool {pool}`, the add-on's `generate --pool {pool}`): a batch "
            "without near-duplicates, not the paper's random batch. The training set's row "
            "stays random draws of real shapes.")


START_NOTES = {
    "train": (" The PSNs' shapes grow from real training parts (`--synthesis-start train`: a "
              "training shape's first-label part at its true placement), not from the latent "
              "prior: a diagnostic, not the paper's loop."),
    "decoded": (" The PSNs' shapes grow from real training parts decoded from their own codes "
                "(`--synthesis-start decoded`: a training shape's first-label part at its true "
                "placement, as the bundle's decoder makes it), not from the latent prior: a "
                "diagnostic, not the paper's loop."),
}


def _f(v, fmt: str = ".2f") -> str:
    return "-" if v is None or (isinstance(v, float) and not np.isfinite(v)) else format(v, fmt)


def _mesh(d: dict, key: str):
    """``d[key]`` where it is the implicit decoder's (mesh) figure, i.e. the voxel one is
    recorded beside it as ``<key>_voxel``; else None (older results measured voxels only)."""
    return d.get(key) if f"{key}_voxel" in d else None


def _voxel(d: dict, key: str):
    return d.get(f"{key}_voxel", d.get(key))


def _pct(v) -> str:
    return _f(v, ".0%")


def verdict_pass_chance(mean: float, sd: float, sets: int, target: float = TARGET_COV
                        ) -> float:
    """Chance that the mean of ``sets`` independent 100-shape COVs, each normal with ``mean``
    and ``sd`` (a pool's or the training set's draws), reaches ``target``: how often a sampler
    that scores as those draws do passes a verdict read on ``sets`` seed sets. Why: one set's
    COV moves by about 3 points, so a mean a point under the bar passes about as often as not."""
    if sets < 1:
        raise ValueError(f"sets must be >= 1, got {sets!r}")
    if sd <= 0:
        return float(mean >= target)
    z = (target - mean) / (sd / math.sqrt(sets))
    return 0.5 * math.erfc(z / math.sqrt(2.0))


def check_targets(r: dict) -> list[str]:
    """One line per target: met / MISSED (or not measured), with the numbers."""
    out = []
    div, syn = r.get("diversity", {}), r.get("synthesis", {})
    cg = div.get("cgan", {}).get("cd_e2")
    for k in ("cimle", "cddpm"):
        v = div.get(k, {}).get("cd_e2")
        if v is None or cg is None:
            out.append(f"- {k} pairwise CD > cGAN's: not measured")
        else:
            out.append(f"- {k} pairwise CD > cGAN's: {'met' if v > cg else 'MISSED'} "
                       f"({v:.2f} vs {cg:.2f})")
    psn_div = {k: v for k, v in div.items() if k in r.get("psns", []) and "pq" in v}
    if psn_div:
        best = max(psn_div, key=lambda k: psn_div[k]["pq"])
        v = psn_div[best]["pq"]
        out.append(f"- positioning quality >= {TARGET_PQ} of 4 for the best PSN: "
                   f"{'met' if v >= TARGET_PQ else 'MISSED'} ({best}: {v:.2f})")
    v = div.get("cimle", {}).get("sd")
    out.append(f"- semantic diversity >= {TARGET_SD_CIMLE} of 4 for cIMLE: " + (
        "not measured" if v is None else f"{'met' if v >= TARGET_SD_CIMLE else 'MISSED'} ({v:.2f})"))
    psn_syn = {k: v for k, v in syn.items() if k in r.get("psns", []) and "cov_pct" in v}
    if psn_syn:
        # Judged on the mean over seed sets where they were played: one set's COV moves by
        # several points, and the first set is the one earlier choices were read on. The best
        # PSN is the one with the best such figure.
        def verdict_cov(v: dict) -> float:
            spread = v.get("seeds", {}).get("cov_pct")
            return v["cov_pct"] if not spread else spread["mean"]

        best = max(psn_syn, key=lambda k: (verdict_cov(psn_syn[k]), -psn_syn[k]["jsd_e2"]))
        b = psn_syn[best]
        spread = b.get("seeds", {}).get("cov_pct")
        cov = verdict_cov(b)
        beside = "" if not spread else (
            f"; mean over {len(spread['values'])} seed sets {spread['mean']:.1f} +- "
            f"{spread['sd']:.1f} %, the verdict's figure")
        pd_ = b.get("seeds", {}).get("pool_draws")
        if pd_:
            beside += (f"; its {pd_['n']}-shape pool draws {pd_['cov_pct']['mean']:.1f} +- "
                       f"{pd_['cov_pct']['sd']:.1f} %")
        dr = syn.get("training_set", {}).get("draws")
        if dr:  # what real shapes score, so a miss can be read against the data's own spread
            beside += (f"; the training set's own {dr['n']}-shape draws "
                       f"{dr['cov_pct']['mean']:.1f} +- {dr['cov_pct']['sd']:.1f} %")
        out.append(f"- COV >= {TARGET_COV:.0f} % for the best PSN: "
                   f"{'met' if cov >= TARGET_COV else 'MISSED'} "
                   f"({best}: {b['cov_pct']:.0f} %{beside})")
        if spread and pd_:
            k = len(spread["values"])
            pc = pd_["cov_pct"]
            line = (f"  - how reliable this {k}-set verdict is: a sampler whose sets score as "
                    f"{best}'s pool draws do ({pc['mean']:.1f} +- {pc['sd']:.1f} %) passes it "
                    f"{100 * verdict_pass_chance(pc['mean'], pc['sd'], k):.0f} % of the time")
            if dr:
                tc = dr["cov_pct"]
                line += (f", the training set's own shapes "
                         f"{100 * verdict_pass_chance(tc['mean'], tc['sd'], k):.0f} %")
            out.append(line + " (each set's COV taken as normal with that mean and spread)")
        ae = syn.get("imnet_baseline", {}).get("jsd_e2")
        out.append("- JSD below the whole-shape baseline's for the best PSN: " + (
            "not measured (no whole-shape baseline)" if ae is None else
            f"{'met' if b['jsd_e2'] < ae else 'MISSED'} ({best}: {b['jsd_e2']:.3f} vs {ae:.3f})"))
    t = r.get("timings_s", {})
    if all(k in r for k in ("diversity", "synthesis", "placement")) and "total" in t:
        minutes = tables_seconds(t) / 60
        out.append(f"- the paper's tables of one category in <= {TARGET_MINUTES:.0f} min on "
                   f"{os.cpu_count()} cores: {'met' if minutes <= TARGET_MINUTES else 'MISSED'} "
                   f"({minutes:.1f} min for {r.get('n')} items per section)")
    return out


def tables_seconds(t: dict) -> float:
    """The paper's tables' share of a run's wall time: without baseline training (cached after
    the first run) and the model metrics (issue 4's section)."""
    return t["total"] - t.get("baseline_training", 0.0) - t.get("models", 0.0)


def run_time(t: dict, workers: int | None = None) -> str:
    """The evaluation's own wall time, with issue 8's tables and issue 4's model metrics (separate
    sections) each given; baseline training (done once per dataset and budget, then cached) is
    stated apart."""
    train = t.get("baseline_training", 0.0)
    own = t["total"] - train
    out = (f"Evaluation time {own / 60:.1f} min on this machine ({os.cpu_count()} CPU cores")
    out += f", rounds played by {workers} processes)" if workers and workers > 1 else ")"
    models = t.get("models")
    if models and own - models > 0:
        out += (f": {tables_seconds(t) / 60:.1f} min for the paper's tables (diversity, "
                f"synthesis, placement) and {models / 60:.1f} min for the model metrics")
    if train:
        out += f". Plus {train / 60:.1f} min training the whole-shape baseline in this run"
    return out + "."


SPREAD_FORMATS = (("cov_pct", ".1f"), ("mmd_e3", ".3f"), ("jsd_e2", ".3f"), ("nna_pct", ".1f"))


def _draws_row(name: str, dr: dict) -> str:
    """A table row of ``reference_draws``' figures (no 1-NNA: no within-set matrix)."""
    cells = _mean_sd_cells(dr, SPREAD_FORMATS[:3])
    return (f"| {name} | {' | '.join(cells)} | - | "
            f"5-95 %: {dr['cov_pct']['p5']:.0f}-{dr['cov_pct']['p95']:.0f} |")


def _mean_sd_cells(spread: dict, formats) -> list[str]:
    return [f"{spread[key]['mean']:{fmt}} +- {spread[key]['sd']:{fmt}}" for key, fmt in formats]


def part_types_lines(syn: dict, note: str, accuracy: dict | None = None) -> list[str]:
    """The part-types table (``weights_tools.part_types``): none for JSONs without it."""
    rows = {k: v["part_types"] for k, v in syn.items() if v.get("part_types")}
    if not rows:
        return []
    boxes = any("training_box" in lv for labels in rows.values() for lv in labels.values())
    L = ["", "Part types (procedural data only: " + note + "). Each synthesized part is typed as "
         "the training part of its label whose PCN code is nearest its own; every seed set's "
         "shapes are counted. The training shapes, the reference in brackets, are typed the "
         "same way, each part as its nearest other training part (so both carry the same "
         "typing errors; the test shapes keep the generator's types). Types: the synthesized "
         "shapes' share of each type. TV: the total variation distance of the two mixes "
         "(points; 0: the same mix). Same type as the nearest test shape: how often a "
         "shape's nearest test shape has the same type of that part (a type drawn often "
         "enough but unlike the real ones lowers it)."
         + (" The test shapes' own parts, typed the same way, come out as the generator made "
            "them: " + ", ".join(f"{lb} {a:.0f} %" for lb, a in accuracy.items()) + "."
            if accuracy else "")
         + (" Part box: each type's parts' box sides, x / y / z, as shares of the whole "
            "shape's box (mean; the training shapes' from their real meshes, so a gap holds "
            "the decoder's share too)." if boxes else ""), "",
         "| method | label | shapes | types: synthesized % (training %) | TV | "
         "same type as the nearest test shape % |" + (" part box by type |" if boxes else ""),
         "|---|---|---|---|---|---|" + ("---|" if boxes else "")]

    def box(b) -> str:
        return "/".join(f"{x:.2f}" for x in b) if b else "-"

    for k, labels in rows.items():
        for lb, v in labels.items():
            mix = ", ".join(f"{t} {v['shares'].get(t, 0.0):.0f} ({share:.0f})"
                            for t, share in v["training_shares"].items())
            row = (f"| {k} | {lb} | {v['typed']} | {mix} | {v['tv_pct']:.1f} | "
                   f"{_f(v['same_type_nearest_pct'], '.0f')} "
                   f"({_f(v['training_same_type_nearest_pct'], '.0f')}) |")
            if boxes:
                row += " " + ", ".join(
                    f"{t} {box(v.get('box', {}).get(t))} ({box(b)})"
                    for t, b in v.get("training_box", {}).items()) + " |"
            L.append(row)
    return L


def render_section(category: str, r: dict) -> str:
    rules = r.get("rules", {})
    cmd = r.get("command", "")
    L = [f"## Evaluation: {category}", "",
         f"Regenerate: `{cmd}` ({r['n']} items per section; weights `{r['weights']}`, data "
         f"`{r['data']}`, dataset hash `{str(r.get('dataset_hash'))[:12]}`). "
         f"{run_time(r['timings_s'], r.get('workers'))}", ""]
    trained = r.get("trained_on_hash")
    if trained and r.get("dataset_hash") and trained != r["dataset_hash"]:
        # The same generator and seed on another machine can give other voxels (floating-point
        # differences at part boundaries): say so, since the figures then are not the manifest's.
        L += [f"**The data is not the bundle's own:** the bundle was trained on dataset hash "
              f"`{trained[:12]}`, these figures were measured on `{r['dataset_hash'][:12]}` "
              "(the same generator and seed, regenerated).", ""]
    div = r.get("diversity")
    if div:
        L += ["### Suggestion diversity (paper Table 1)", "",
              f"{r['n']} test initial parts ("
              + ("any part of the shape, drawn per round: `--initial-part any`"
                 if rules.get("initial_part") == "any" else "first label present")
              + "), 4 suggestions each, true "
              "shape frame. ED: Euclidean distance of the 64^3 binary grids; CD (squared "
              "distances) and EMD (exact matching on 512-point seeded subsamples, mean matched "
              "distance) on occupied-voxel points rescaled into the unit sphere, x 10^2. "
              "Paper numbers: its Table 1 (all datasets).", "",
              "| method | ED | CD | EMD | paper ED | paper CD | paper EMD | empty / failed |",
              "|---|---|---|---|---|---|---|---|"]
        for k, v in div.items():
            p = PAPER_DIVERSITY.get(k, (None,) * 3)
            L.append(f"| {k} | {_f(v.get('ed'))} | {_f(v.get('cd_e2'))} | {_f(v.get('emd_e2'))} "
                     f"| {_f(p[0])} | {_f(p[1])} | {_f(p[2])} | {v['empty_suggestions']} / "
                     f"{v['failed_rounds']} |")
        th = r.get("thresholds", {})
        L += ["", "### Automatic stand-ins for the human counts (paper Table 2), out of 4", "",
              "- VD: suggestions whose smallest CD (unit-sphere voxel points) to another "
              f"suggestion of the round exceeds {th.get('vd_cd', float('nan')):.4g} (5th "
              "percentile of the CD between two distinct real test parts of the same label).",
              "- SD: distinct labels (engine classifier) among the 4.",
              "- VQ: the decoded part (part frame, voxel points) lies within CD of some real "
              "test part of its label no larger than the 95th percentile of the real parts' own "
              "leave-one-out nearest-neighbour CD (" + ", ".join(
                  f"{k} {v:.3g}" for k, v in th.get("vq_cd", {}).items()) + ").",
              f"- PQ: the placed part touches the initial part (1 voxel at 64^3), overlaps it "
              f"by <= {_pct(rules.get('max_overlap'))} of its volume and stays in [-0.5, 0.5]^3 (+1 voxel).",
              "- Reference rows: `retrieval` (baseline) and `test_parts`: the other parts of the "
              "same test shape at their true placement (VD/VQ/PQ rescaled to out of 4), which "
              "shows what real data scores under the same rules.",
              "", "| method | VD | SD | VQ | PQ | paper VD / SD / VQ / PQ (human) |",
              "|---|---|---|---|---|---|"]
        for k, v in div.items():
            p = PAPER_COUNTS.get(category, {}).get(k)
            L.append(f"| {k} | {_f(v.get('vd'))} | {_f(v.get('sd'))} | {_f(v.get('vq'))} | "
                     f"{_f(v.get('pq'))} | {' / '.join(map(str, p)) if p else '-'} |")
        if any("pq_overlap" in v for v in div.values()):
            L += ["", "Why suggestions miss PQ (per round, out of 4; one can break several "
                  "rules):", "", "| method | not touching | overlap > "
                  f"{_pct(rules.get('max_overlap'))} | outside the box |", "|---|---|---|---|"]
            L += [f"| {k} | {_f(v.get('pq_detached'))} | {_f(v.get('pq_overlap'))} | "
                  f"{_f(v.get('pq_outside'))} |" for k, v in div.items() if "pq_overlap" in v]
    syn = r.get("synthesis")
    if syn:
        L += ["", "### Shape synthesis (paper Table 3)", "",
              f"{r['n']} shapes per method vs {r['n']} test shapes, 2048 area-weighted surface "
              "points, every shape normalised alike (bbox centred, longest side 1). CD on "
              "squared distances; JSD on Achlioptas' 28^3 grid in the ball of radius 0.5, base "
              "2 as in their code; 1-NNA on 512-point subsamples. Novelty: mean CD (x 10^3, "
              "512 points) to the nearest training shape; copies: share closer than "
              f"{r.get('copy_threshold_cd', float('nan')):.4g} (the 5th percentile of the test "
              "shapes' own nearest-training CD, so about 5 % for held-out real shapes)."
              + START_NOTES.get(rules.get("synthesis_start"), "")
              + choice_note(int(rules.get("synthesis_choose", 1)))
              + pool_note(int(rules.get("synthesis_pool", 1))), "",
              "| method | COV % | MMD x10^3 | JSD x10^2 | 1-NNA % | novelty NN x10^3 | copies % "
              "| paper COV / MMD / JSD |", "|---|---|---|---|---|---|---|---|"]
        paper = PAPER_SYNTH.get(category, {})
        for k, v in syn.items():
            p = paper.get(k) or (paper.get("IM-NET") if k == "imnet_baseline" else None)
            tag = " (IM-NET)" if k == "imnet_baseline" and p else ""
            L.append(f"| {k} | {_f(v.get('cov_pct'), '.0f')} | {_f(v.get('mmd_e3'), '.3f')} | "
                     f"{_f(v.get('jsd_e2'), '.3f')} | {_f(v.get('nna_pct'), '.0f')} | "
                     f"{_f(v.get('novelty_mean_nn_e3'), '.3f')} | {_f(v.get('copy_pct'), '.0f')}"
                     f" | {' / '.join(map(str, p)) + tag if p else '-'} |")
        off = {k: v for k, v in syn.items() if "parts_off" in v}
        retries = int(rules.get("synthesis_retries", 0))
        if off:  # what COV cannot see: a shape whose legs hang under the seat still covers one
            # JSONs from before the part bank's count render without its columns
            unlike_cols = any("unlike_shapes" in v["parts_off"] for v in off.values())
            L += ["", "Parts off the rest in the table's synthesized shapes: an added part that, "
                  "after the contact snap, is more than one voxel (64^3) from the assembly or "
                  "has a piece (26-connected) touching nothing. Failed: the synthesis stopped "
                  "(no usable suggestion in a round); those shapes are not in the table. "
                  + ("Under a pool, failed counts the shapes short of those scored, and the "
                     "brackets how many of the grown ones failed (others stood in for them). "
                     if any("pool_failed" in v for v in off.values()) else "")
                  + (f"Regrown (`--synthesis-retries {retries}`, as the add-on's generate "
                     "does): shapes whose first growth left a part off (or failed), kept from a "
                     "later growth from a seed derived from their own (another initial part and "
                     f"rounds; at most {retries} more; the first whole growth is kept, else the "
                     "first growth)." if retries else
                     "Every shape grown once, as in the paper (the add-on's generate grows a "
                     "shape with a part off again: `--synthesis-retries 2`).")]
            if unlike_cols:
                L += ["Unlike any real part: an added part farther from every training part of "
                      "its label than the bundle's part bank allows, or (banks since session 49) "
                      "whose mesh is smaller along some axis than half the 1st percentile of its "
                      "label's real training parts (a round shows one only when no other "
                      "candidate passes)."]
            L += ["", "| method | failed | regrown | shapes with a part off | parts off, by label |"
                  + (" shapes with a part unlike any real one | unlike, by label |"
                     if unlike_cols else ""),
                  "|---|---|---|---|---|" + ("---|---|" if unlike_cols else "")]
            for k, v in off.items():
                po = v["parts_off"]
                labels = ", ".join(f"{n} {c}" for n, c in po["by_label"].items()) or "-"
                failed = str(v.get("failed", 0)) + (
                    f" ({v['pool_failed']} of {v['pool_grown']} grown)" if "pool_failed" in v
                    else "")
                row = (f"| {k} | {failed} | {_f(po.get('regrown'), 'd')} | "
                       f"{po['shapes']} / {po['of']} | {labels} |")
                if unlike_cols:
                    unlike = ", ".join(f"{n} {c}" for n, c in
                                       po.get("unlike_by_label", {}).items()) or "-"
                    row += (f" {po['unlike_shapes']} / {po['of']} | {unlike} |"
                            if "unlike_shapes" in po else " - | - |")
                L.append(row)
        spread = {k: v["seeds"] for k, v in syn.items() if "seeds" in v}
        if spread:
            k0 = next(iter(spread.values()))
            L += [""]
            by_command: dict[str, list[str]] = {}  # runs of their own, on the same bundle and data
            for k, cmd in seeds_commands(r).items():
                by_command.setdefault(cmd, []).append(k)
            for cmd, ks in by_command.items():
                L += [f"Regenerate ({', '.join(ks)}): `{cmd}`." if len(by_command) > 1
                      else f"Regenerate: `{cmd}`.", ""]
            L += [f"The same synthesis played with {len(k0['offsets'])} sets of round seeds "
                  "(the k-th shape's rounds seeded k + offset; offsets "
                  f"{', '.join(map(str, k0['offsets']))}; the first is the table above): mean "
                  "+- sample standard deviation, and the values.", "",
                  "| method | COV % | MMD x10^3 | JSD x10^2 | 1-NNA % | COV values |",
                  "|---|---|---|---|---|---|"]
            for k, v in spread.items():
                cells = _mean_sd_cells(v, SPREAD_FORMATS)
                vals = ", ".join(f"{x:.0f}" for x in v["cov_pct"]["values"])
                L.append(f"| {k} | {' | '.join(cells)} | {vals} |")
            for k, v in spread.items():
                if "pool_draws" in v:
                    L.append(_draws_row(f"{k}, {v['pool_draws']['draws']} pool draws",
                                        v["pool_draws"]))
            dr = syn.get("training_set", {}).get("draws")
            if dr:
                L.append(_draws_row(f"training_set, {dr['draws']} draws", dr))
                L += ["", f"The last row is the yardstick for the spread: {dr['draws']} random "
                      f"sets of {dr['n']} of the {dr['pool']} training shapes (real shapes from "
                      "the data's own distribution, none in the test set), scored against the "
                      "test shapes like a method's 100 shapes. It is what a sampler as good as "
                      "the data would score"
                      + (f"; {100 * dr['share_cov_at_target']:.0f} % of its draws reach COV >= "
                         f"{dr['target_cov']:.0f} %." if "share_cov_at_target" in dr else ".")]
            pooled = [v["pool_draws"] for v in spread.values() if "pool_draws" in v]
            if pooled:
                L += ["", f"A pool-draws row scores {pooled[0]['draws']} random sets of "
                      f"{pooled[0]['n']} of the method's {pooled[0]['pool']} shapes over all "
                      "its seed sets, drawn as the training set's are, so the two rows compare "
                      "like for like."]
        L += part_types_lines(syn, r.get("part_types_note", ""), r.get("part_types_accuracy"))
        ae = syn.get("imnet_baseline", {}).get("training")
        if ae:
            latent = ("then an IM-NET-style latent GAN (WGAN-GP; MLP generator and critic) "
                      f"on its frozen training latents, {ae['gan_steps']} generator steps "
                      f"({ae['gan_seconds']:.0f} s)" if "gan_steps" in ae else
                      "with a Gaussian latent model (not IM-NET's latent GAN)")
            if "budget" in ae:  # fixed work (session 53 on)
                cpu = ae.get("ae_cpu_seconds", 0) + ae.get("gan_cpu_seconds", 0)
                clock = (f"; budget fixed work (those epochs and steps), whatever the "
                         f"machine's speed or load ({cpu:.0f} s of one core's CPU time here)")
            elif "budget_clock" in ae:
                clock = (f"; budget {ae['budget_seconds']:g} s of {ae['budget_clock']}, so a "
                         "loaded machine does not shorten it")
            else:
                clock = f"; budget {ae.get('budget_seconds', 0):g} s of wall-clock time"
            L += ["", f"Whole-shape baseline: 32^3 voxel AE trained {ae['epochs']} epochs "
                  f"({ae.get('ae_seconds', ae['seconds']):.0f} s, train IoU "
                  f"{ae['train_iou']:.2f}), {latent}{clock}; retrieval: nearest training "
                  "assembly context in the encoder's y, its part at its true placement."]
    pl = r.get("placement")
    if pl:
        L += ["", "### Placement check on test reconstructions", "",
              f"{pl['shapes']} test shapes ({pl['parts']} parts); each part placed from the AE "
              f"reconstruction of its normalised grid; misplaced: translation error > "
              f"{_f(rules.get('misplaced_translation'), 'g')} (shape extent 1) or scale error > "
              f"{_pct(rules.get('misplaced_scale'))}. Paper: 29 / "
              "100 ShapeNet chairs, 27 / 100 airplanes, 0 PML chairs / guitars (visual).", "",
              "| head | shapes misplaced | parts misplaced | mean t error | mean scale error |",
              "|---|---|---|---|---|"]
        for k, v in pl["heads"].items():
            L.append(f"| {k} | {v['shapes_misplaced']} / {pl['shapes']} | "
                     f"{v['parts_misplaced']} / {pl['parts']} | {v['t_err_mean']:.4f} | "
                     f"{v['s_err_mean']:.1%} |")
    mm = r.get("models")
    if mm:
        man = mm.get("manifest", {})
        refined = "unrefined_placed_iou" in mm
        L += ["", "### Model metrics on the test split (issue 4)", ""]
        if r.get("models_command"):  # measured by a run of its own, on the same bundle and data
            L += [f"Regenerate: `{r['models_command']}`.", ""]
        L += [f"{mm['n_test_parts']} test parts, each placed given the rest of its shape; the heads "
              "see the PCN reconstruction. Placed IoU (mesh) = the implicit decoder's part, what a "
              "suggestion's mesh is, read at the 64^3 shape-grid voxel centres at the predicted "
              "(s, t), vs the ground-truth placed part; placed IoU (voxel) = the PCN's 32^3 "
              "reconstruction resampled there instead (what training logs, and what manifests "
              "before session 10 called placed IoU). Ceilings: the ground-truth part at its "
              "ground-truth placement, and the reconstruction at the ground-truth placement.", "",
              "| metric | assembly-aware | geometry-only | bundle manifest |",
              "|---|---|---|---|",
              f"| PCN IoU (32^3) | {mm['pcn_iou']:.3f} | | {_f(man.get('pcn_iou'), '.3f')} |",
              f"| translation error (extent 1) | {mm['placement_translation_error']:.4f} | "
              f"{mm['geometry_only_placement_translation_error']:.4f} | "
              f"{_f(man.get('placement_translation_error'), '.4f')} |",
              f"| median scale error | {mm['placement_scale_error']:.1%} | "
              f"{mm['geometry_only_placement_scale_error']:.1%} | "
              f"{_f(man.get('placement_scale_error'), '.3f')} |",
              f"| placed IoU at 64^3, mesh | {_f(_mesh(mm, 'placed_iou'), '.3f')} | "
              f"{_f(_mesh(mm, 'geometry_only_placed_iou'), '.3f')} | "
              f"{_f(_mesh(man, 'placed_iou'), '.3f')} |",
              f"| placed IoU at 64^3, voxel | {_voxel(mm, 'placed_iou'):.3f} | "
              f"{_voxel(mm, 'geometry_only_placed_iou'):.3f} | "
              f"{_f(_voxel(man, 'placed_iou'), '.3f')} |",
              f"| placed IoU at 32^3 | {mm['placed_iou_32']:.3f} | "
              f"{mm['geometry_only_placed_iou_32']:.3f} | {_f(man.get('placed_iou_32'), '.3f')} |",
              f"| implicit decoder IoU (64^3, {mm['decoder_iou_parts']} test parts) | "
              f"{mm['decoder_iou']:.3f} | | {_f(man.get('decoder_iou'), '.3f')} |",
              f"| ceiling: GT part, GT placement (64^3) | {mm['placed_iou_ceiling']:.3f} | | |",
              f"| ceiling: reconstruction, GT placement (64^3, voxel) | "
              f"{_voxel(mm, 'placed_iou_gt_placement'):.3f} | | |",
              f"| ceiling: decoder's part, GT placement (64^3, mesh) | "
              f"{_f(_mesh(mm, 'placed_iou_gt_placement'), '.3f')} | | |"]
        if refined:
            L += ["", "The assembly-aware figures are after the placement refiner's corrections "
                  "(as suggestions are placed); the head alone, before them: translation error "
                  f"{mm['unrefined_placement_translation_error']:.4f}, median scale error "
                  f"{mm['unrefined_placement_scale_error']:.1%}, placed IoU "
                  f"{mm['unrefined_placed_iou']:.3f} at 64^3 "
                  f"({'mesh' if 'unrefined_placed_iou_voxel' in mm else 'voxel'}) and "
                  f"{mm['unrefined_placed_iou_32']:.3f} at 32^3."]
        if mm.get("by_label"):
            kind = "mesh" if "placed_iou_voxel" in mm else "voxel"
            L += ["", f"Per label, the assembly-aware head as shipped (placed IoU at 64^3, {kind}; "
                  "translation error in shape units, mean absolute per axis):", "",
                  "| label | parts | placed IoU | at GT placement | translation error | x | y | z |",
                  "|---|---|---|---|---|---|---|---|"]
            for name, v in mm["by_label"].items():
                x, y, z = v["translation_error_xyz"]
                L.append(f"| {name} | {v['parts']} | {v['placed_iou']:.3f} | "
                         f"{v['placed_iou_gt_placement']:.3f} | {v['translation_error']:.4f} | "
                         f"{x:.4f} | {y:.4f} | {z:.4f} |")
    if any(k in r for k in ("diversity", "synthesis", "placement")):
        L += ["", "### Targets", ""] + check_targets(r)
    t = r["timings_s"]
    L += ["", "Timings (s): " + ", ".join(f"{k} {v:.0f}" for k, v in t.items())]
    if any(k.startswith("workers_") for k in t):
        L += ["", "`workers_*`: seconds the round-playing processes spent on that PSN's jobs "
                  "(summed over them). They run beside each other and beside this process's "
                  "own stages (the other entries), so the entries do not add up to the total."]
    return "\n".join(L) + "\n"


def seeds_commands(details: dict) -> dict:
    """{psn: the command that measured its seed spread}; JSONs from before per-PSN merges
    carry one command for every PSN with a spread."""
    if "seeds_commands" in details:
        return dict(details["seeds_commands"])
    one = details.get("seeds_command")
    return {k: one for k, v in details.get("synthesis", {}).items() if one and "seeds" in v}


def update_results(path: Path, category: str, r: dict) -> None:
    """Replace only the text between this category's markers (appended if absent)."""
    begin, end = f"<!-- eval:{category}:begin -->", f"<!-- eval:{category}:end -->"
    text = path.read_text() if path.is_file() else "# Results\n"
    block = f"{begin}\n{render_section(category, r)}{end}"
    if begin in text and end in text:
        head, rest = text.split(begin, 1)
        text = head + block + rest.split(end, 1)[1]
    else:
        text = text.rstrip("\n") + "\n\n" + block + "\n"
    path.write_text(text)
