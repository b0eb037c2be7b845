"""A suggestion session per category: loads the weights once, then suggests, rerolls, replaces.

The one engine API used by the Blender panel, headless scripts and the evaluation::

    session = Session("chair")
    rnd = session.suggest(Assembly([PartMesh(verts, faces)]), n=4, model="cimle", seed=0)
    rnd.suggestions[0].verts          # world coordinates, at the artist's scale
    session.reroll(rnd, 2)            # a new sample in place of suggestion 2
    session.replace(assembly, 0, n=4) # alternatives for part 0, conditioned on the others
"""
from __future__ import annotations

import os
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Sequence

import numpy as np
import torch

from . import label_plan, pipeline
from .assembly import Assembly, AssemblyError, Frame, PartMesh
from .contact import left_off
from .pipeline import Models, Round, Suggestion
from .selection import FilterConfig
from .weights import WeightsError, bundle_fingerprint, load_bundle

SHIPPED_WEIGHTS = Path(__file__).resolve().parents[1] / "weights"
CATEGORIES = ("chair", "airplane", "guitar")


class CategoryError(LookupError):
    """No weights for the requested category."""


def weights_dirs(extra: str | os.PathLike | None = None) -> list[Path]:
    """Where bundles are looked for: a user folder first (user-trained), then the shipped ones."""
    dirs = []
    if extra:
        dirs.append(Path(extra))
    dirs.append(SHIPPED_WEIGHTS)
    return dirs


def available_categories(extra: str | os.PathLike | None = None) -> list[str]:
    found = []
    for d in weights_dirs(extra):
        if d.is_dir():
            found += [p.name for p in sorted(d.iterdir()) if (p / "manifest.json").is_file()]
    return sorted(set(found))


def find_bundle(category: str, extra: str | os.PathLike | None = None) -> Path:
    for d in weights_dirs(extra):
        if (d / category / "manifest.json").is_file():
            return d / category
    have = available_categories(extra)
    raise CategoryError(f"no weights for category {category!r}; available: "
                        f"{', '.join(have) if have else 'none'}")


def load_models(bundle: Path, device: str = "cpu") -> tuple[Models, dict]:
    loaded = load_bundle(bundle, device=device)
    mods, manifest = loaded["modules"], loaded["manifest"]
    if "classifier" not in mods and "label_classifier" in mods:
        mods["classifier"] = mods["label_classifier"]
    needed = ("pcn", "decoder", "classifier", "localizer_geometry_only")
    missing = [name for name in needed if name not in mods]
    psns = {name[4:]: m for name, m in mods.items() if name.startswith("psn_")}
    if missing or not psns:
        raise WeightsError(f"{bundle}: the bundle lacks "
                           f"{', '.join(missing + ([] if psns else ['any psn_* model']))}")
    # Ship whichever placement head the evaluation found better (manifest "placement_head").
    head = manifest.get("placement_head", "assembly_aware")
    use_aware = head == "assembly_aware" and "localizer" in mods
    localizer = mods["localizer"] if use_aware else mods["localizer_geometry_only"]
    labels = tuple(manifest.get("labels") or mods["classifier"].config.labels)
    summary = manifest.get("dataset") or {}
    models = Models(autoencoder=mods["pcn"], localizer=localizer,
                    localizer_geometry=mods["localizer_geometry_only"], decoder=mods["decoder"],
                    classifier=mods["classifier"], psns=psns, labels=labels,
                    assembly_aware=use_aware,
                    refiner=mods.get("refiner") if use_aware else None,
                    placement_sampler=mods.get("placement_sampler") if use_aware else None,
                    overlap_limit=dict(summary.get("part_overlap") or {}),
                    part_bank=mods.get("part_bank"),
                    label_above={lb: tuple(v)
                                 for lb, v in (summary.get("label_above") or {}).items()})
    prior = mods.get("prior")
    return models, {"manifest": manifest, "prior": prior}


@dataclass
class SynthesizedShape:
    parts: list[Suggestion]
    path: tuple[int, ...]  # branch taken at each iteration (for synthesis trees)
    attempt: int = 0       # 0: grown from the seed's own rounds; k: the k-th regrowth

    def parts_off(self) -> list[str]:
        """Labels of the added parts left off the rest after the contact snap
        (``contact.left_off``: more than a voxel away, or with a piece touching nothing)."""
        return [p.label for p in self.parts[1:]
                if left_off(p.scores.get("gap_voxels", 0.0), p.scores.get("detached_pieces", 0))]

    def _unlike(self) -> list[Suggestion]:
        return [p for p in self.parts[1:] if not p.scores.get("plausible", True)]

    def parts_unlike(self) -> list[str]:
        """Labels of the added parts the bundle's part bank found like no real part of their
        label, or smaller than any (a round shows one only when no other candidate passes)."""
        return [p.label for p in self._unlike()]

    def faults(self) -> list[str]:
        """What may look wrong, in words ("legs off the rest", "back unlike any real one",
        "legs smaller than any real one")."""
        return ([f"{lb} off the rest" for lb in self.parts_off()]
                + [f"{p.label} {'smaller than' if p.scores.get('undersized') else 'unlike'} "
                   f"any real one" for p in self._unlike()])

    def faulty(self) -> bool:
        """A part off the rest or like no real part: what ``synthesize`` grows again."""
        return bool(self.faults())


def round_seed(seed: int, iteration: int, leaf: int) -> int:
    """The seed of ``synthesize``'s round ``iteration`` on its ``leaf``-th shape so far."""
    return int(np.random.SeedSequence([seed, iteration, leaf]).generate_state(1)[0])


class Session:
    """Loads one category's weights once; every call is deterministic for its seed."""

    def __init__(self, category: str, weights_dir: str | os.PathLike | None = None,
                 device: str = "cpu", threads: int | None = None,
                 filters: FilterConfig | None = None, vary_placement: bool = True):
        if threads:
            torch.set_num_threads(int(threads))
        if device == "cuda" and not torch.cuda.is_available():
            device = "cpu"  # a preference for CUDA on a machine without it is not an error
        self.category = category
        self.bundle = find_bundle(category, weights_dir)
        self.models, extra = load_models(self.bundle, device)
        self.manifest: dict = extra["manifest"]
        self.fingerprint = bundle_fingerprint(self.manifest)  # which weights made its shapes
        self.prior = extra["prior"]
        self.filters = filters or FilterConfig()
        # placement draws switched off change shapes only where the bundle ships a sampler
        self._fixed_placement = not vary_placement and self.models.placement_sampler is not None
        if not vary_placement:  # every candidate where the placement head says (no draws)
            self.models.placement_sampler = None

    def shape_options(self) -> dict:
        """The session's settings besides its weights that change the shapes it makes, those
        not at their defaults only (so a record made at the defaults reads the same as before):
        e.g. ``{"filters": {"snap_voxels": 0.0}, "vary_placement": False}`` (the latter only
        where the bundle has placement draws to switch off)."""
        default = FilterConfig()
        changed = {f.name: getattr(self.filters, f.name) for f in fields(default)
                   if getattr(self.filters, f.name) != getattr(default, f.name)}
        return {**({"filters": changed} if changed else {}),
                **({"vary_placement": False} if self._fixed_placement else {})}

    @property
    def labels(self) -> tuple[str, ...]:
        return self.models.labels

    @property
    def psn_kinds(self) -> list[str]:
        return sorted(self.models.psns)

    # -- suggestions -----------------------------------------------------------------------

    def suggest(self, assembly: Assembly, n: int = 4, model: str = "cimle", seed: int = 0,
                label: str | Sequence[str] | None = None, resolution: int = 64,
                progress: pipeline.Progress | None = None) -> Round:
        """n suggestions complementing ``assembly`` (only parts labelled ``label``, or any of
        several labels); the frame is estimated once and kept."""
        rnd = pipeline.suggest_round(self.models, assembly, n, model, seed, label, resolution,
                                     self.filters, progress=progress or pipeline._no_progress)
        assembly.frame = rnd.frame
        return rnd

    def condition(self, assembly: Assembly) -> pipeline.Condition:
        """Steps 1-3 alone (frame, assembly grid, code): to rebuild a round from saved state."""
        cond = pipeline.condition_on(self.models, assembly)
        assembly.frame = cond.frame
        return cond

    def reroll(self, rnd: Round, index: int,
               progress: pipeline.Progress | None = None) -> Suggestion:
        """A new sample in place of ``rnd.suggestions[index]``, unlike all the others shown."""
        if not 0 <= index < len(rnd.suggestions):
            raise AssemblyError(f"suggestion index {index} out of range 0..{len(rnd.suggestions) - 1}")
        rnd.rerolls += 1
        seed = int(np.random.SeedSequence([rnd.seed, rnd.rerolls]).generate_state(1)[0])
        existing = [s.latent for s in rnd.suggestions]
        new, _, _ = pipeline.propose(self.models, rnd.cond, 1, rnd.model, seed, rnd.label,
                                     rnd.resolution, self.filters, existing=existing,
                                     exclude=rnd.excluded or None,
                                     progress=progress or pipeline._no_progress)
        rnd.suggestions[index] = new[0]
        return new[0]

    def replace(self, assembly: Assembly, part_index: int, n: int = 4, model: str = "cimle",
                seed: int = 0, resolution: int = 64,
                progress: pipeline.Progress | None = None) -> Round:
        """Suggestions to replace one part, conditioned on the others (same label by default)."""
        removed = assembly.parts[part_index] if 0 <= part_index < len(assembly.parts) else None
        rest = assembly.without(part_index)
        if not rest.parts:
            raise AssemblyError("replacing the only part leaves nothing to condition on; "
                                "use initial_parts instead")
        if rest.frame is None:
            rest.frame = pipeline.estimate_frame(self.models, assembly)
            assembly.frame = rest.frame
        z_removed, label = self._encode_part(removed)
        rnd = pipeline.suggest_round(self.models, rest, n, model, seed, label, resolution,
                                     self.filters, exclude=[z_removed],
                                     progress=progress or pipeline._no_progress)
        return rnd

    @torch.no_grad()
    def _encode_part(self, part: PartMesh) -> tuple[np.ndarray, str]:
        grid, _, _ = pipeline.normalised_part_grid(pipeline.part_triangles([part]))
        z, predicted = pipeline.code_and_label(self.models, grid)
        return z[0].numpy(), part.label if part.label in self.labels else predicted

    # -- starting parts and batch synthesis ------------------------------------------------

    def as_start(self, part: PartMesh, scale: float, translation: Sequence[float]
                 ) -> Suggestion:
        """An existing part (shape frame, placed at ``scale``, ``translation``) as a
        ``synthesize`` start: its code and label (the part's own, else the classifier's)."""
        z, label = self._encode_part(part)
        return Suggestion(np.asarray(part.verts, dtype=np.float64), np.asarray(part.faces),
                          label, 1.0, z, float(scale),
                          np.asarray(translation, dtype=np.float64))

    @torch.no_grad()
    def initial_parts(self, n: int = 4, seed: int = 0, label: str | None = None,
                      frame: Frame | None = None, resolution: int = 64,
                      progress: pipeline.Progress | None = None) -> list[Suggestion]:
        """Starting parts sampled from the bundle's prior per label (a Gaussian, a mixture, or
        a kernel around the training parts' own codes and placements, ``LatentPrior``), placed
        where the prior draws them (bundles whose prior models placement) or where the
        geometry-only head puts them."""
        pipeline.validate_n(n)
        if self.prior is None:
            raise WeightsError(f"{self.bundle}: the bundle has no latent prior for initial parts")
        if label is not None and label not in self.labels:
            raise AssemblyError(f"unknown part label {label!r}; this category has "
                                f"{', '.join(self.labels)}")
        frame = frame or Frame((0.0, 0.0, 0.0), 1.0)
        gen = torch.Generator().manual_seed(int(seed))
        z, labels, placed, vol = self._draw_initial(
            n, gen, None if label is None else self.labels.index(label))
        # a placement prior draws where the part sits; older bundles regress it from the part
        s, t = placed if placed is not None else self.models.localizer_geometry(vol)
        out = []
        progress = progress or pipeline._no_progress
        for i in range(n):
            progress(i / n, "decode_mesh")
            verts, faces = pipeline.mesh_latent(self.models, z[i], resolution, vol[i:i + 1])
            si, ti = float(s[i]), t[i].double().numpy()
            if placed is not None:  # a drawn placement can put the part past the shape box
                ti = pipeline.into_shape_box(verts, si, ti)
            out.append(Suggestion(pipeline.to_world(verts, si, ti, frame), faces,
                                  self.labels[int(labels[i])], 1.0, z[i].numpy().copy(), si, ti))
        return out

    def _draw_initial(self, n: int, gen: torch.Generator, label: int | None
                      ) -> tuple[torch.Tensor, torch.Tensor, tuple | None, torch.Tensor]:
        """The prior's codes, labels, placements and 32^3 reconstructions; with the prior's
        ``redraw_unlike``, a code the part bank finds like no real part (judged on what it
        decodes to, as candidates are) is drawn again with its label, so label frequencies
        keep the prior's."""
        bank, prior, ae = self.models.part_bank, self.prior, self.models.autoencoder
        nearest = None if bank is None else (
            lambda codes, lbs: bank.nearest(codes, lbs.numpy())[1])
        z, labels, placed = prior.sample_placed(n, gen, label, nearest=nearest)
        vol = torch.sigmoid(ae.decode(z))
        tries = int(getattr(prior.config, "redraw_unlike", 0))
        if bank is None or tries == 0:
            return z, labels, placed, vol

        def unlike(rows: torch.Tensor) -> torch.Tensor:
            code = pipeline.reconstruction_code(ae, vol[rows])
            return torch.as_tensor(~bank.plausible(code, labels[rows].numpy()))

        bad = torch.nonzero(unlike(torch.arange(n)))[:, 0]
        for _ in range(tries):
            if len(bad) == 0:
                break
            for k in labels[bad].unique().tolist():  # in label order: deterministic per seed
                rows = bad[labels[bad] == k]
                z2, _, placed2 = prior.sample_placed(len(rows), gen, k, nearest=nearest)
                z[rows] = z2
                vol[rows] = torch.sigmoid(ae.decode(z2))
                if placed is not None:
                    placed[0][rows], placed[1][rows] = placed2[0], placed2[1]
            bad = bad[unlike(bad)]
        return z, labels, placed, vol

    def synthesize(self, iterations: int = 3, branching: int = 1, seed: int = 0,
                   model: str = "cimle", start_label: str | None = None,
                   resolution: int = 64, retries: int = 2, start: Suggestion | None = None,
                   choose_from: int = 1) -> list[SynthesizedShape]:
        """The paper's iterative loop with automated selection: one initial part, then
        ``iterations`` rounds; each shape so far grows into ``branching`` shapes per round
        (suggestions drawn farthest-point, so branches differ).

        The labels the shape grows are planned first (``label_plan``): ``1 + iterations`` of
        them (at most every label), drawn from the training split's label frequencies, so a
        3-part chair is a seat, a back and legs. Each round asks for any planned label the
        shape lacks (the PSN's candidates pick which); a shape stops growing when it has them
        all. Bundles without recorded frequencies let each round take any missing label, and
        stop a shape when a round offers only labels it already has. Returns every leaf
        shape.

        With ``branching`` 1, a shape that ends with a part off the rest
        (``SynthesizedShape.parts_off``) or like no real part (``parts_unlike``), or whose
        growth fails, is grown again from a seed
        derived from ``seed`` (another initial part, label plan and rounds), up to
        ``retries`` times: the first whole one is kept, else the first that grew (a regrowth
        stops at its first such part, so it costs only the rounds up to it); if every growth
        fails, the first error is raised.
        Some initial parts leave a PSN no attached candidate at all (every legs latent for a
        high, wide seat decodes to broken legs under it), so neither re-ranking within the
        round nor other picks in the rounds from that part mend them.

        ``start``: grow from this part (in the shape frame, e.g. a real part at its true
        placement) instead of one drawn from the latent prior; every regrowth keeps it.

        ``choose_from``: each round shows this many suggestions, as the sidebar does, and the
        automated selection keeps ``branching`` of them at random (the paper's randomized
        choice). 1, the default, keeps the round's first pick, an ordinary sample of the PSN;
        more keeps one of a farthest-point spread."""
        if iterations < 0 or branching < 1:
            raise AssemblyError("iterations must be >= 0 and branching >= 1")
        if not isinstance(choose_from, int) or not 1 <= choose_from <= pipeline.MAX_N:
            raise AssemblyError(f"choose_from must be an integer from 1 to {pipeline.MAX_N}, "
                                f"got {choose_from!r}")
        if retries < 0:
            raise AssemblyError("retries must be >= 0")
        first, first_error = None, None
        for attempt in range(retries + 1 if branching == 1 else 1):
            try:
                # Once a whole shape is all a regrowth can add, it stops at its first fault.
                got = self._grow(iterations, branching, seed, model, start_label, resolution,
                                 attempt, give_up=first is not None, start=start,
                                 choose_from=choose_from)
            except AssemblyError as exc:  # a growth that fails loses nothing: try the next
                first_error = first_error or exc
                continue
            if got is None:
                continue
            if not got[0].faulty():
                return got
            first = first or got
        if first is None:
            raise first_error
        return first

    def _grow(self, iterations: int, branching: int, seed: int, model: str,
              start_label: str | None, resolution: int, attempt: int, give_up: bool = False,
              start: Suggestion | None = None, choose_from: int = 1
              ) -> list[SynthesizedShape] | None:
        """``synthesize``'s growth; ``attempt`` > 0 grows from a seed derived from ``seed``
        (attempt 0 is the seed itself, so shapes that grow whole do not change). ``give_up``:
        None as soon as an added part is off the rest or like no real part."""
        if attempt:
            seed = int(np.random.SeedSequence([seed, 7, attempt]).generate_state(1)[0])
        if start is None:
            start = self.initial_parts(1, seed, start_label or self.labels[0],
                                       resolution=resolution)[0]
        freq = label_plan.frequency_of(self.manifest)
        plan = None if freq is None else label_plan.label_set(
            start.label, 1 + iterations, freq, np.random.default_rng([seed, 1]))
        frame = Frame((0.0, 0.0, 0.0), 1.0)
        leaves = [SynthesizedShape([start], (), attempt)]
        for it in range(iterations):
            grown = []
            for k, leaf in enumerate(leaves):
                present = {p.label for p in leaf.parts}
                step_seed = round_seed(seed, it, k)
                label = None
                if plan is not None:
                    label = label_plan.missing(plan, present)
                    if not label:  # the plan is complete
                        grown.append(leaf)
                        continue
                asm = Assembly([p.as_part() for p in leaf.parts], frame)
                try:
                    rnd = pipeline.suggest_round(self.models, asm, max(branching, choose_from),
                                                 model, step_seed, label=label,
                                                 resolution=resolution, filters=self.filters)
                except pipeline.NoPartError:  # no candidate offered a planned label
                    grown.append(leaf)
                    continue
                # A part whose label the shape already has (a second set of legs) means no
                # candidate offered what it lacks: the shape is complete (3-part chairs exist).
                new = [sug for sug in rnd.suggestions if sug.label not in present]
                if len(new) > branching:  # the automated user's choice among those shown
                    keep = np.random.default_rng([step_seed, 3]).choice(len(new), branching,
                                                                         replace=False)
                    new = [new[i] for i in sorted(keep)]
                if not new:
                    grown.append(leaf)
                for b, sug in enumerate(new):
                    grown.append(SynthesizedShape(leaf.parts + [sug], leaf.path + (b,), attempt))
            leaves = grown
            if give_up and any(leaf.faulty() for leaf in leaves):
                return None
        return leaves
