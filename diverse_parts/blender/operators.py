"""Operators (their bl_idnames are the public scripting API).

Engine operators share one pattern (``_EngineOperator``): ``prepare`` reads Blender data on the
main thread and returns a worker function that only calls the engine; ``apply`` writes the
result into Blender, again on the main thread. ``execute`` runs both blocking (scripts,
``blender -b``, the bpy module); ``invoke`` in interactive Blender runs the worker in a thread
and polls it from a modal timer, so the UI stays responsive and Esc / Cancel leave the scene
untouched. Every finished operator is one undo step.
"""
from __future__ import annotations

import random
import uuid
from typing import Any, Callable

import bpy
import numpy as np
from mathutils import Vector

from ..engine import pipeline
from ..engine.assembly import Assembly, AssemblyError, Frame
from ..engine.pipeline import Round, Suggestion
from ..engine.session import CategoryError
from ..engine.voxelize import VoxelizeError
from ..engine.weights import WeightsError
from . import jobs
from . import scene as dp_scene
from .preferences import session_options

ENGINE_ERRORS = (AssemblyError, VoxelizeError, WeightsError, CategoryError)

# Conditions (frame, assembly code) of recent rounds by round id: a reroll needs no new
# voxelize + encode. After reload / undo a missing one is rebuilt from the stored state.
_conditions: dict[str, pipeline.Condition] = {}
_MAX_CONDITIONS = 8


def _remember_condition(round_id: str, cond: pipeline.Condition) -> None:
    _conditions[round_id] = cond
    while len(_conditions) > _MAX_CONDITIONS:
        _conditions.pop(next(iter(_conditions)))


def _session_getter(context: bpy.types.Context) -> Callable[[], Any]:
    opts = session_options(context)
    category = context.scene.diverse_parts.category
    return lambda: jobs.get_session(category, **opts)


def _next_seed(settings, bump: bool) -> int:
    """The seed to use: random if asked, else the panel's (+1 for a reroll). It is shown in
    the panel only once the call succeeds (see ``_EngineOperator._finish``)."""
    if settings.random_seed:
        return random.randrange(0, 2**31 - 1)
    return int(settings.seed) + (1 if bump else 0)


def active_suggestion(context: bpy.types.Context) -> bpy.types.Object | None:
    obj = context.active_object
    if dp_scene.is_suggestion(obj):
        return obj
    return dp_scene.list_object(context.scene.diverse_parts.suggestion_index)


def _selected_parts(context: bpy.types.Context) -> list[bpy.types.Object]:
    return [o for o in context.selected_objects
            if not dp_scene.is_suggestion(o) and not dp_scene.is_instance(o)]


def _stub(obj: bpy.types.Object) -> Suggestion:
    """A shown suggestion as the engine needs it for a reroll (its latent, not its mesh)."""
    info = dp_scene.suggestion_info(obj)
    return Suggestion(np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64), info["label"],
                      info.get("label_prob", 1.0), np.asarray(obj[dp_scene.PROP_LATENT],
                                                              dtype=np.float32),
                      info["scale"], np.asarray(info["translation"]))


class _EngineOperator:
    bl_options = {"REGISTER", "UNDO"}

    _job: jobs.Job | None = None
    _timer = None

    # -- to implement ----------------------------------------------------------------------
    def prepare(self, context: bpy.types.Context) -> Callable[[jobs.Job], Any]:
        raise NotImplementedError

    def apply(self, context: bpy.types.Context, result: Any) -> None:
        raise NotImplementedError

    # -- shared ----------------------------------------------------------------------------
    @classmethod
    def _idle(cls) -> bool:
        if jobs.busy():
            cls.poll_message_set("A Diverse Parts job is running")
            return False
        return True

    def _prepare_or_report(self, context):
        try:
            return self.prepare(context)
        except ENGINE_ERRORS as exc:
            self.report({"ERROR"}, str(exc))
            return None

    def execute(self, context: bpy.types.Context) -> set[str]:
        work = self._prepare_or_report(context)
        if work is None:
            return {"CANCELLED"}
        return self._finish(context, jobs.run_blocking(self.bl_label, work))

    def invoke(self, context: bpy.types.Context, event) -> set[str]:
        if bpy.app.background or context.window is None:
            return self.execute(context)
        work = self._prepare_or_report(context)
        if work is None:
            return {"CANCELLED"}
        self._job = jobs.start(self.bl_label, work)
        wm = context.window_manager
        self._timer = wm.event_timer_add(0.1, window=context.window)
        wm.progress_begin(0, 100)
        wm.modal_handler_add(self)
        return {"RUNNING_MODAL"}

    def modal(self, context: bpy.types.Context, event) -> set[str]:
        job = self._job
        if event.type == "ESC" and event.value == "PRESS":
            job.cancel()
            return {"RUNNING_MODAL"}
        if event.type == "Z" and (event.ctrl or event.oskey):
            return {"RUNNING_MODAL"}  # no undo mid-job: the result is applied to this state
        if event.type != "TIMER":
            return {"PASS_THROUGH"}
        context.window_manager.progress_update(int(job.fraction * 100))
        if context.workspace is not None:
            context.workspace.status_text_set(
                f"Diverse Parts: {job.title} - {job.stage} {int(job.fraction * 100)}%"
                "   (Esc to cancel)")
        _redraw_panels(context)
        if not job.done:
            return {"RUNNING_MODAL"}
        context.window_manager.event_timer_remove(self._timer)
        context.window_manager.progress_end()
        if context.workspace is not None:
            context.workspace.status_text_set(None)
        job.thread.join()
        result = self._finish(context, job)
        _redraw_panels(context)
        return result

    def _finish(self, context: bpy.types.Context, job: jobs.Job) -> set[str]:
        if job.cancelled:
            self.report({"WARNING"}, f"{job.title} cancelled; nothing was changed")
            return {"CANCELLED"}
        if job.error is not None:
            err = job.error
            msg = str(err) if isinstance(err, ENGINE_ERRORS) else f"{type(err).__name__}: {err}"
            self.report({"ERROR"}, msg)
            return {"CANCELLED"}
        try:
            self.apply(context, job.result)
        except ENGINE_ERRORS as exc:
            self.report({"ERROR"}, str(exc))
            return {"CANCELLED"}
        seed = getattr(self, "_seed", None)
        if seed is not None:  # show the seed used, so the round can be reproduced
            context.scene.diverse_parts.seed = seed
        note = caveat_note(dp_scene.suggestion_objects(context.scene))
        if note:
            self.report({"WARNING"}, note)
        return {"FINISHED"}


def caveat_note(objs: list[bpy.types.Object]) -> str | None:
    """One line naming the shown suggestions that failed a check (``Suggestion.caveats``),
    e.g. "1 of 4 suggestions may look wrong: DP legs 3 (off the assembly)"; None if none."""
    flagged = [(o.name, dp_scene.suggestion_info(o).get("caveats") or []) for o in objs]
    flagged = [(name, c) for name, c in flagged if c]
    if not flagged:
        return None
    k, n = len(flagged), len(objs)
    return (f"{k} of {n} suggestion{'s' if n != 1 else ''} may look wrong (too few passed "
            f"every check): " + "; ".join(f"{name} ({', '.join(c)})" for name, c in flagged))


def _redraw_panels(context: bpy.types.Context) -> None:
    screen = context.screen
    for area in (screen.areas if screen else ()):
        if area.type == "VIEW_3D":
            area.tag_redraw()


# ---- showing a round -----------------------------------------------------------------------

def _show_round(context: bpy.types.Context, suggestions: list[Suggestion], state: dict,
                frame: Frame, context_objs: list[bpy.types.Object],
                instance_of: Callable[[], bpy.types.Collection] | None
                ) -> list[bpy.types.Object]:
    """Replace what is shown by ``suggestions``, each beside a linked instance of the assembly
    (``instance_of`` makes the collection to instance, after the old round is cleared)."""
    scene = context.scene
    dp_scene.clear_suggestions(scene)
    instanced = instance_of() if instance_of is not None else None
    coll = dp_scene.get_collection(scene, dp_scene.SUGGESTIONS)
    parts = [_bbox_world(o) for o in context_objs]  # the box is enough for the layout
    offsets = dp_scene.layout_offsets(parts, [s.verts for s in suggestions], len(suggestions))
    if instance_of is None:  # no assembly to compare with: first slot at the true place
        step = offsets[0] if offsets else (0.0, 0.0, 0.0)
        offsets = [(i * step[0], 0.0, 0.0) for i in range(len(suggestions))]
    objs = []
    for i, (sug, off) in enumerate(zip(suggestions, offsets)):
        if instanced is not None:
            dp_scene.instance_empty(instanced, off, coll, i)
        objs.append(dp_scene.suggestion_object(sug, state["id"], i, off, coll))
    dp_scene.write_frame(scene, frame)
    dp_scene.write_round(scene, state)
    if objs:
        scene.diverse_parts.suggestion_index = dp_scene.list_index(objs[0])
        dp_scene.select_only(context, [objs[0]], objs[0])
    return objs


def _bbox_world(obj: bpy.types.Object) -> np.ndarray:
    return np.array([obj.matrix_world @ Vector(c)
                     for c in obj.bound_box])


def _parts_for(context: bpy.types.Context, objs: list[bpy.types.Object]):
    depsgraph = context.evaluated_depsgraph_get()
    return [dp_scene.part_from_object(o, depsgraph) for o in objs]


def _lookup(names: list[str]) -> list[bpy.types.Object]:
    objs = [bpy.data.objects.get(n) for n in names]
    if any(o is None for o in objs):
        raise AssemblyError("an assembly part was deleted or renamed while the job ran")
    return objs


def _round_state(kind: str, settings, seed: int, n: int, cond_uids: list[str],
                 **extra) -> dict:
    return {"id": uuid.uuid4().hex, "kind": kind, "category": settings.category,
            "model": settings.model, "seed": seed, "n": n, "label": settings.label,
            "resolution": int(settings.resolution), "rerolls": 0, "cond_uids": cond_uids,
            **extra}


# ---- operators -----------------------------------------------------------------------------

class DP_OT_new_initial(_EngineOperator, bpy.types.Operator):
    """Add N starting parts sampled from the learned part space, at the 3D cursor"""

    bl_idname = "diverse_parts.new_initial"
    bl_label = "New Initial Parts"

    @classmethod
    def poll(cls, context):
        return context.scene is not None and cls._idle()

    def prepare(self, context, seed: int | None = None):
        settings = context.scene.diverse_parts
        seed = _next_seed(settings, bump=False) if seed is None else seed
        self._seed = seed
        n, label, res = settings.count, settings.label, int(settings.resolution)
        # One model unit = one scene unit, centred at the cursor: a ~1 unit tall first part.
        frame = Frame(tuple(context.scene.cursor.location), 1.0)
        get = _session_getter(context)
        self._state = _round_state("initial", settings, seed, n, [],
                                   frame=frame.to_dict())

        def work(job):
            job.progress(0.0, "loading weights")
            session = get()
            job.progress(0.1, "sampling")
            return frame, session.initial_parts(n, seed, label, frame, res)
        return work

    def apply(self, context, result):
        frame, parts = result
        _show_round(context, parts, self._state, frame, [], None)


class DP_OT_suggest(_EngineOperator, bpy.types.Operator):
    """Suggest N parts that complete the selected mesh objects (the assembly)"""

    bl_idname = "diverse_parts.suggest"
    bl_label = "Suggest Parts"

    @classmethod
    def poll(cls, context):
        if not cls._idle():
            return False
        if not _selected_parts(context):
            cls.poll_message_set("Select the mesh objects of the partial assembly")
            return False
        return True

    def prepare(self, context):
        settings = context.scene.diverse_parts
        sel = _selected_parts(context)
        objs = [o for o in sel if o.type == "MESH"]
        if not objs:
            what = "is not a mesh object" if len(sel) == 1 else "are not mesh objects"
            raise AssemblyError(f"no mesh selected: {', '.join(o.name for o in sel)} {what}; "
                                "select the mesh parts of the assembly")
        skipped = [o.name for o in sel if o.type != "MESH"]
        if skipped:
            self.report({"WARNING"}, f"ignoring non-mesh objects: {', '.join(skipped)}")
        parts = _parts_for(context, objs)
        frame = _frame_for(context.scene, objs)
        seed = _next_seed(settings, bump=False)
        return self._work(context, settings, objs, parts, frame, seed)

    def _work(self, context, settings, objs, parts, frame, seed):
        n, model, label = settings.count, settings.model, settings.label
        res = int(settings.resolution)
        get = _session_getter(context)
        self._names = [o.name for o in objs]
        self._seed = seed

        def work(job):
            job.progress(0.0, "loading weights")
            session = get()
            job.progress(0.05, "conditioning on the assembly")
            return session.suggest(Assembly(parts, frame), n, model, seed, label, res,
                                   progress=job.progress)
        return work

    def apply(self, context, rnd: Round):
        scene = context.scene
        objs = _lookup(self._names)
        uids = dp_scene.set_assembly(scene, objs)
        state = _round_state("suggest", scene.diverse_parts, self._seed,
                             len(rnd.suggestions), uids)
        _remember_condition(state["id"], rnd.cond)
        _show_round(context, rnd.suggestions, state, rnd.frame, objs,
                    lambda: dp_scene.get_collection(scene, dp_scene.ASSEMBLY))


def _frame_for(scene: bpy.types.Scene, objs: list[bpy.types.Object]) -> Frame | None:
    """Keep the stored frame while the assembly grows (it shares a part with the last one);
    a wholly new assembly gets a freshly estimated frame."""
    frame = dp_scene.read_frame(scene)
    if frame is None:
        return None
    known = {o.get(dp_scene.PROP_UID) for o in dp_scene.assembly_objects(scene)}
    state = dp_scene.read_round(scene) or {}
    known |= set(state.get("cond_uids", ()))
    known.discard(None)
    return frame if any(o.get(dp_scene.PROP_UID) in known for o in objs) else None


class DP_OT_reroll(_EngineOperator, bpy.types.Operator):
    """Replace all shown suggestions with new ones (a new seed)"""

    bl_idname = "diverse_parts.reroll"
    bl_label = "Reroll All"

    @classmethod
    def poll(cls, context):
        if not cls._idle():
            return False
        if dp_scene.read_round(context.scene) is None:
            cls.poll_message_set("No suggestions to reroll")
            return False
        return True

    def prepare(self, context):
        scene = context.scene
        settings = scene.diverse_parts
        state = dp_scene.read_round(scene)
        seed = _next_seed(settings, bump=True)
        if state["kind"] == "initial":
            return DP_OT_new_initial.prepare(self, context, seed)
        if state["kind"] == "replace":
            return _ReplaceWork.make(self, context, state["cond_uids"], state["replaced_uid"],
                                     seed)
        else:
            objs = dp_scene.objects_by_uid(scene, state["cond_uids"])
            if not objs:
                raise AssemblyError("the assembly these suggestions were made for is gone")
            self._names = [o.name for o in objs]
            return DP_OT_suggest._work(self, context, settings, objs,
                                       _parts_for(context, objs), dp_scene.read_frame(scene),
                                       seed)

    def apply(self, context, result):
        kind = dp_scene.read_round(context.scene)["kind"]
        if kind == "initial":
            DP_OT_new_initial.apply(self, context, result)
        elif kind == "replace":
            _ReplaceWork.apply(self, context, result)
        else:
            DP_OT_suggest.apply(self, context, result)


def _round_condition(context, state: dict, get_session) -> Callable[[], pipeline.Condition]:
    """The round's condition: cached, else rebuilt (after reload) from the stored assembly
    parts and frame. Reading the parts happens now, on the main thread."""
    cond = _conditions.get(state["id"])
    if cond is not None:
        return lambda: cond
    scene = context.scene
    objs = dp_scene.objects_by_uid(scene, state["cond_uids"])
    if not objs:
        raise AssemblyError("the assembly these suggestions were made for is gone; "
                            "select it and Suggest again")
    parts = _parts_for(context, objs)
    frame = dp_scene.read_frame(scene)

    def build():
        session = get_session()
        c = pipeline.condition_on(session.models, Assembly(parts, frame))
        _remember_condition(state["id"], c)
        return c
    return build


class DP_OT_reroll_one(_EngineOperator, bpy.types.Operator):
    """Replace only the active suggestion with a new one, unlike the others shown"""

    bl_idname = "diverse_parts.reroll_one"
    bl_label = "Reroll Active"

    @classmethod
    def poll(cls, context):
        if not cls._idle():
            return False
        if active_suggestion(context) is None:
            cls.poll_message_set("Make one of the suggestions active")
            return False
        return True

    def prepare(self, context):
        scene = context.scene
        state = dp_scene.read_round(scene)
        obj = active_suggestion(context)
        info = dp_scene.suggestion_info(obj)
        if state is None or info["round"] != state["id"]:
            raise AssemblyError(f"{obj.name!r} is not part of the current suggestions")
        self._name, self._index = obj.name, info["index"]
        get = _session_getter(context)
        stubs = [_stub(o) for o in dp_scene.suggestion_objects(scene)]
        index = [i for i, o in enumerate(dp_scene.suggestion_objects(scene))
                 if o.name == obj.name][0]
        if state["kind"] == "initial":
            frame = Frame.from_dict(state["frame"])
            seed = int(np.random.SeedSequence([state["seed"], state["rerolls"] + 1])
                       .generate_state(1)[0] % (2**31))

            def work(job):
                session = get()
                return session.initial_parts(1, seed, state["label"], frame,
                                             state["resolution"])[0]
            return work
        cond_of = _round_condition(context, state, get)
        excluded = [np.asarray(z, dtype=np.float32) for z in state.get("excluded", [])]

        def work(job):
            job.progress(0.0, "conditioning")
            cond = cond_of()
            session = get()
            rnd = Round(stubs, cond, state["model"], state["seed"], {}, {}, state["label"],
                        state["resolution"], state["rerolls"], excluded)
            job.progress(0.2, "sampling")
            return session.reroll(rnd, index)
        return work

    def apply(self, context, sug: Suggestion):
        scene = context.scene
        state = dp_scene.read_round(scene)
        obj = bpy.data.objects.get(self._name)
        if obj is None:
            raise AssemblyError("the suggestion was deleted while the job ran")
        info = dp_scene.suggestion_info(obj)
        dp_scene.replace_suggestion_mesh(obj, sug)
        dp_scene.write_suggestion_props(obj, sug, state["id"], info["index"],
                                        tuple(info["offset"]))
        state["rerolls"] += 1
        dp_scene.write_round(scene, state)
        dp_scene.select_only(context, [obj], obj)


class _ReplaceWork:
    """Shared by replace_part and a reroll of a replacement round."""

    @staticmethod
    def make(op, context, rest_uids: list[str], replaced_uid: str, seed: int):
        scene = context.scene
        rest = dp_scene.objects_by_uid(scene, rest_uids)
        target = dp_scene.objects_by_uid(scene, [replaced_uid])
        if not rest or not target:
            raise AssemblyError("the parts of this replacement are gone")
        return _ReplaceWork.work(op, context, target[0], rest, seed)

    @staticmethod
    def work(op, context, target: bpy.types.Object, rest: list[bpy.types.Object], seed: int):
        """Main thread: read the parts; returns the worker (part 0 is the one replaced)."""
        scene = context.scene
        settings = scene.diverse_parts
        objs = [target] + rest
        parts = _parts_for(context, objs)
        frame = _frame_for(scene, objs)
        n, model, res = settings.count, settings.model, int(settings.resolution)
        get = _session_getter(context)
        op._names = [o.name for o in objs]
        op._seed = seed

        def work(job):
            job.progress(0.0, "loading weights")
            session = get()
            job.progress(0.05, "conditioning on the other parts")
            return session.replace(Assembly(parts, frame), 0, n, model, seed, res)
        return work

    @staticmethod
    def apply(op, context, rnd: Round):
        scene = context.scene
        objs = _lookup(op._names)
        target, rest = objs[0], objs[1:]
        # The replaced part stays in the assembly until a replacement is adopted.
        dp_scene.set_assembly(scene, objs)
        state = _round_state("replace", scene.diverse_parts, op._seed, len(rnd.suggestions),
                             [o[dp_scene.PROP_UID] for o in rest],
                             replaced_uid=target[dp_scene.PROP_UID],
                             excluded=[[float(v) for v in z] for z in rnd.excluded])
        _remember_condition(state["id"], rnd.cond)
        _show_round(context, rnd.suggestions, state, rnd.frame, rest,
                    lambda: dp_scene.context_collection(rest))


class DP_OT_replace_part(_EngineOperator, bpy.types.Operator):
    """Suggest alternatives for the active assembly part, conditioned on the other parts"""

    bl_idname = "diverse_parts.replace_part"
    bl_label = "Replace Active Part"

    @classmethod
    def poll(cls, context):
        if not cls._idle():
            return False
        obj = context.active_object
        if obj is None or obj.type != "MESH" or dp_scene.is_suggestion(obj):
            cls.poll_message_set("Make the assembly part to replace active")
            return False
        return True

    def prepare(self, context):
        scene = context.scene
        target = context.active_object
        # The others: the other selected meshes, else the rest of the target's assembly.
        sel = [o for o in _selected_parts(context) if o.type == "MESH" and o != target]
        members = dp_scene.assembly_objects(scene)
        rest = sel or ([o for o in members if o != target] if target in members else [])
        if not rest:
            raise AssemblyError(f"replacing {target.name!r} needs other parts to condition "
                                "on: select them too, or add the part to the assembly")
        seed = _next_seed(scene.diverse_parts, bump=False)
        return _ReplaceWork.work(self, context, target, rest, seed)

    def apply(self, context, rnd: Round):
        _ReplaceWork.apply(self, context, rnd)


class DP_OT_adopt(bpy.types.Operator):
    """Add the active suggestion to the assembly at its true place; remove the others"""

    bl_idname = "diverse_parts.adopt"
    bl_label = "Adopt Suggestion"
    bl_options = {"REGISTER", "UNDO"}

    @classmethod
    def poll(cls, context):
        if jobs.busy():
            cls.poll_message_set("A Diverse Parts job is running")
            return False
        if active_suggestion(context) is None:
            cls.poll_message_set("Make one of the suggestions active")
            return False
        return True

    def execute(self, context):
        scene = context.scene
        obj = active_suggestion(context)
        info = dp_scene.suggestion_info(obj)
        state = dp_scene.read_round(scene) or {}
        for other in dp_scene.suggestion_objects(scene):
            if other != obj:
                dp_scene.remove_object(other)
        coll_s = bpy.data.collections.get(dp_scene.SUGGESTIONS)
        for o in list(coll_s.objects):
            if dp_scene.is_instance(o):
                dp_scene.remove_object(o)
        if state.get("kind") == "initial":
            # A starting part begins a new assembly (the old parts stay in the scene).
            dp_scene.set_assembly(scene, [])
        assembly = dp_scene.get_collection(scene, dp_scene.ASSEMBLY)
        if state.get("kind") == "replace":
            for old in dp_scene.objects_by_uid(scene, [state.get("replaced_uid")]):
                # Keep the artist's replaced part (hidden, out of the assembly): undo-free
                # recovery; it is removed only if it would otherwise be orphaned.
                if old.name in assembly.objects:
                    if len(old.users_collection) == 1:
                        scene.collection.objects.link(old)
                    assembly.objects.unlink(old)
                old.hide_set(True)
                old.hide_render = True
        obj.location = obj.location - Vector(info["offset"])
        assembly.objects.link(obj)
        coll_s.objects.unlink(obj)
        label = info["label"]
        obj.name = label
        obj.data.name = label
        del obj[dp_scene.PROP_SUGGESTION]
        del obj[dp_scene.PROP_LATENT]
        obj[dp_scene.PROP_LABEL] = label
        dp_scene.clear_suggestions(scene)
        dp_scene.ensure_uid(obj, {o.get(dp_scene.PROP_UID) for o in assembly.objects
                                  if o != obj})
        dp_scene.select_only(context, dp_scene.assembly_objects(scene), obj)
        self.report({"INFO"}, f"adopted {obj.name!r} into {assembly.name!r}")
        return {"FINISHED"}


class DP_OT_clear(bpy.types.Operator):
    """Remove all shown suggestions"""

    bl_idname = "diverse_parts.clear"
    bl_label = "Clear Suggestions"
    bl_options = {"REGISTER", "UNDO"}

    @classmethod
    def poll(cls, context):
        if jobs.busy():
            return False
        coll = bpy.data.collections.get(dp_scene.SUGGESTIONS)
        return coll is not None and len(coll.objects) > 0

    def execute(self, context):
        n = dp_scene.clear_suggestions(context.scene)
        self.report({"INFO"}, f"removed {n} suggestions")
        return {"FINISHED"}


class DP_OT_cancel(bpy.types.Operator):
    """Stop the running Diverse Parts job (the scene stays as it was)"""

    bl_idname = "diverse_parts.cancel"
    bl_label = "Cancel"
    bl_options = {"INTERNAL"}

    @classmethod
    def poll(cls, context):
        return jobs.busy()

    def execute(self, context):
        job = jobs.current()
        if job is not None:
            job.cancel()
        return {"FINISHED"}


@bpy.app.handlers.persistent
def _cancel_on_load(*_args) -> None:
    """Loading another file while a job runs: cancel it (its result would have no home)."""
    job = jobs.current()
    if job is not None:
        job.cancel()


def register_extra() -> None:
    bpy.app.handlers.load_pre.append(_cancel_on_load)


def unregister_extra() -> None:
    if _cancel_on_load in bpy.app.handlers.load_pre:
        bpy.app.handlers.load_pre.remove(_cancel_on_load)


classes = (DP_OT_new_initial, DP_OT_suggest, DP_OT_reroll, DP_OT_reroll_one,
           DP_OT_replace_part, DP_OT_adopt, DP_OT_clear, DP_OT_cancel)
