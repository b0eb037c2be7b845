"""Engine calls off the main thread, and the cached engine sessions they use.

A ``Job`` runs one engine call in a ``threading.Thread``; the modal operator that started it
polls ``job.done`` from a window-manager timer and only then touches Blender data, on the main
thread. Cancelling sets a flag: the engine's ``progress(fraction, stage)`` callback raises
``Cancelled`` at its next call, and whatever the job returns afterwards is discarded, so the
scene stays exactly as it was. bpy is never used here (the worker must not touch it).
"""
from __future__ import annotations

import os
import threading
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

from ..engine.selection import FilterConfig
from ..engine.session import Session

WEIGHTS_ENV = "DIVERSE_PARTS_WEIGHTS"


class Cancelled(Exception):
    """Raised inside the engine's progress callback when the artist cancels."""


@dataclass
class Job:
    title: str
    fn: Callable[["Job"], Any]
    fraction: float = 0.0
    stage: str = "starting"
    result: Any = None
    error: BaseException | None = None
    cancel_requested: bool = False
    thread: threading.Thread | None = None
    done_event: threading.Event = field(default_factory=threading.Event)

    @property
    def done(self) -> bool:
        return self.done_event.is_set()

    @property
    def cancelled(self) -> bool:
        return self.cancel_requested or isinstance(self.error, Cancelled)

    def progress(self, fraction: float, stage: str) -> None:
        """The engine's progress callback (called from the worker thread)."""
        if self.cancel_requested:
            raise Cancelled(f"{self.title} cancelled")
        self.fraction = float(fraction)
        self.stage = str(stage)

    def cancel(self) -> None:
        self.cancel_requested = True

    def run(self) -> "Job":
        try:
            self.result = self.fn(self)
            if self.cancel_requested:  # an engine call without progress hooks: drop its result
                self.result = None
                self.error = Cancelled(f"{self.title} cancelled")
        except BaseException as exc:  # reported on the main thread
            self.error = exc
        finally:
            self.fraction = 1.0
            self.done_event.set()
        return self


_current: Job | None = None
_lock = threading.Lock()


def current() -> Job | None:
    """The running job, or None; a cancelled job counts until its thread has really ended."""
    job = _current
    if job is not None and job.done and (job.thread is None or not job.thread.is_alive()):
        return None
    return job


def busy() -> bool:
    return current() is not None


def start(title: str, fn: Callable[[Job], Any]) -> Job:
    """Run ``fn(job)`` in a daemon thread (one job at a time: models are shared)."""
    global _current
    with _lock:
        if busy():
            raise RuntimeError("another Diverse Parts job is still running")
        job = Job(title, fn)
        job.thread = threading.Thread(target=job.run, name=f"diverse_parts: {title}",
                                      daemon=True)
        _current = job
    job.thread.start()
    return job


def run_blocking(title: str, fn: Callable[[Job], Any]) -> Job:
    """The same job on the calling thread (background mode and scripts)."""
    return Job(title, fn).run()


# ---- sessions ------------------------------------------------------------------------------

_sessions: dict[tuple[str, str, str], Session] = {}
_sessions_lock = threading.Lock()


def resolve_weights_dir(pref_dir: str | None, package: str | None = None) -> str:
    """The extra weights folder: $DIVERSE_PARTS_WEIGHTS, else the preference, else the
    extension's user directory (only when installed as an extension), else none."""
    env = os.environ.get(WEIGHTS_ENV, "").strip()
    if env:
        return str(Path(env).expanduser())
    if pref_dir and pref_dir.strip():
        return str(Path(pref_dir.strip()).expanduser())
    if package and package.startswith("bl_ext."):
        try:
            import bpy  # only for the path lookup; never called from a worker

            return bpy.utils.extension_path_user(package, path="weights", create=True)
        except (ValueError, RuntimeError, AttributeError):
            return ""
    return ""


def get_session(category: str, device: str = "cpu", weights_dir: str = "",
                threads: int | None = None, snap: bool = True, vary_placement: bool = True
                ) -> Session:
    """One Session per (category, device, weights dir, snap, placement draws), loaded once (may
    take a second)."""
    key = (category, device.lower(), weights_dir or "", bool(snap), bool(vary_placement))
    with _sessions_lock:
        session = _sessions.get(key)
        if session is None:
            filters = FilterConfig() if snap else FilterConfig(snap_voxels=0.0)
            session = Session(category, weights_dir=weights_dir or None, device=device.lower(),
                              threads=threads or None, filters=filters,
                              vary_placement=vary_placement)
            _sessions[key] = session
        return session


def clear_sessions() -> None:
    with _sessions_lock:
        _sessions.clear()
