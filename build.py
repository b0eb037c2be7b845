#!/usr/bin/env python3
"""One entry point for developers and CI.

    python3 build.py setup   create/refresh .venv with the pinned dependencies
    python3 build.py test    setup, then run the whole pytest suite
    python3 build.py demo    setup, then the headless demo on the shipped weights
    python3 build.py bench   setup, then the engine benchmarks

Only the standard library is used here, so it runs on a bare Python 3.11.
"""
from __future__ import annotations

import hashlib
import os
import subprocess
import sys
import venv
from pathlib import Path

ROOT = Path(__file__).resolve().parent
VENV = ROOT / ".venv"
REQUIREMENTS = ROOT / "requirements.txt"
STAMP = VENV / ".diverse-parts-requirements.sha256"


def venv_python() -> Path:
    return VENV / ("Scripts/python.exe" if os.name == "nt" else "bin/python")


def run(cmd: list[str], **kw) -> int:
    print("+", " ".join(str(c) for c in cmd), flush=True)
    return subprocess.call([str(c) for c in cmd], cwd=ROOT, **kw)


def setup() -> None:
    if sys.version_info[:2] != (3, 11):
        sys.exit(f"build.py: Python 3.11 is required (Blender 4.2-5.0 and bpy 5.0.1 use it); "
                 f"this is {sys.version.split()[0]}")
    digest = hashlib.sha256(REQUIREMENTS.read_bytes()).hexdigest()
    if venv_python().exists() and STAMP.exists() and STAMP.read_text().strip() == digest:
        return  # already up to date: setup is quick when done
    if not venv_python().exists():
        print(f"build.py: creating {VENV}", flush=True)
        venv.EnvBuilder(with_pip=True).create(VENV)
    rc = run([venv_python(), "-m", "pip", "install", "--disable-pip-version-check",
              "-r", REQUIREMENTS])
    if rc != 0:
        sys.exit(f"build.py: installing {REQUIREMENTS.name} failed (exit {rc})")
    STAMP.write_text(digest)


def main(argv: list[str]) -> int:
    if not argv or argv[0] in ("-h", "--help", "help"):
        print(__doc__)
        return 0
    cmd, rest = argv[0], argv[1:]
    if cmd not in ("setup", "test", "demo", "bench"):
        print(f"build.py: unknown command {cmd!r}\n{__doc__}", file=sys.stderr)
        return 2
    setup()
    py = venv_python()
    if cmd == "setup":
        return 0
    if cmd == "test":
        return run([py, "-m", "pytest", "tests", *rest])
    if cmd == "demo":
        return run([py, "-m", "diverse_parts", "demo", *rest])
    if cmd == "bench":
        return run([py, "-m", "diverse_parts", "bench", *rest])
    return 2


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
