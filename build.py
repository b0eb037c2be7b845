#!/usr/bin/env python3
"""One entry point for developers and CI.

    python3 build.py setup   create/refresh .venv with the pinned dependencies
    python3 build.py test    setup, then run the whole pytest suite
    python3 build.py demo    setup, then the headless demo on the shipped weights
    python3 build.py bench   setup, then the engine benchmarks
    python3 build.py zip [--platform linux-x64,windows-x64,macos-arm64] [--output-dir dist]
                             setup, then the installable extension zip(s), one per platform:
                             dist/diverse_parts-<version>-<platform>.zip

Only the standard library is used here, so it runs on a bare Python 3.11.
"""
from __future__ import annotations

import argparse
import hashlib
import os
import re
import shutil
import subprocess
import sys
import tempfile
import tomllib
import venv
import zipfile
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


# ---- the extension zip ---------------------------------------------------------------------
#
# The zip is built by Blender's own extension tool (bl_pkg's blender_ext.py, shipped in the bpy
# package) from a staged directory, build/stage-XXXX/: the package's files (the contents of
# diverse_parts/, so that __init__.py sits beside the manifest, as Blender expects), a copy of
# blender_manifest.toml with "platforms", "wheels" and an explicit [build] "paths" list filled
# in, and wheels/. tests/, weights_tools/, docs/ and the dev files are never staged.
#
# Deterministic: the file list is sorted and explicit ([build] paths: blender_ext.py would
# otherwise take os.scandir's order), every staged file gets one fixed mtime and mode, and the
# tool runs with TZ=UTC (zip entries store local time), so the same tree gives the same bytes.
#
# The version lives in one place: blender_manifest.toml's "version" (the zip's name reads it).

BUILD = ROOT / "build"  # holds the stage while building: build/stage-XXXX/, removed after
WHEELS = ROOT / "wheels"
MANIFEST = ROOT / "blender_manifest.toml"
PACKAGE = ROOT / "diverse_parts"
# Files of the package that ship; anything else found there is reported and left out.
SHIP_SUFFIXES = (".py", ".json", ".safetensors")
# 2024-01-01 00:00:00 UTC, or $SOURCE_DATE_EPOCH (reproducible-builds convention).
FIXED_MTIME = int(os.environ.get("SOURCE_DATE_EPOCH", "1704067200"))

# What the add-on imports that Blender does not bundle (torch, scipy, scikit-image, safetensors;
# the versions of those four come from requirements.txt), plus their declared runtime
# dependencies, pinned to the versions the test environment runs. numpy is NOT shipped:
# Blender bundles it (and a second numpy would shadow Blender's). tqdm is left out too: only the
# command line uses it, and it falls back to plain lines without it.
FROM_REQUIREMENTS = ("torch", "scipy", "scikit-image", "safetensors")
DEPENDENCY_PINS = {
    # torch's: filelock, typing-extensions, setuptools, sympy (-> mpmath), networkx,
    # jinja2 (-> MarkupSafe), fsspec
    "filelock": "4.5.1",
    "typing_extensions": "4.16.0",
    "setuptools": "84.2.1",
    "sympy": "1.14.0",
    "mpmath": "1.3.0",
    "networkx": "3.6.1",
    "jinja2": "3.1.6",
    "markupsafe": "3.0.4",
    "fsspec": "2026.9.0",
    # scikit-image's: scipy, networkx, pillow, imageio, tifffile, packaging, lazy-loader
    "pillow": "13.0.0",
    "imageio": "2.38.2",
    "tifffile": "2026.3.3",
    "packaging": "26.4",
    "lazy_loader": "0.6",
}
# Blender platform -> the wheel platform tags pip may take, best first (Blender 4.2+ needs
# glibc 2.28 on Linux). On Linux torch must be the CPU build (torch==X+cpu: on this machine from
# pip's find-links /opt/wheels; never PyPI's multi-GB CUDA build); PyPI's Windows and macOS
# torch wheels are CPU builds already.
PLATFORMS = {
    "linux-x64": [f"manylinux_2_{m}_x86_64" for m in range(28, 16, -1)]
                 + ["manylinux2014_x86_64"],
    "windows-x64": ["win_amd64"],
    "macos-arm64": ["macosx_12_0_arm64", "macosx_14_0_arm64"],
}
DEFAULT_PLATFORM = "linux-x64"


def _norm(name: str) -> str:
    return re.sub(r"[-_.]+", "_", name).lower()


def manifest_data() -> dict:
    return tomllib.loads(MANIFEST.read_text())


def wheel_pins(platform: str) -> dict[str, str]:
    """{normalized name: exact version} of every wheel the extension ships for ``platform``."""
    pins: dict[str, str] = {}
    for line in REQUIREMENTS.read_text().splitlines():
        m = re.match(r"\s*([A-Za-z0-9_.-]+)\s*==\s*([^\s;#]+)", line)
        if m and m.group(1).lower() in FROM_REQUIREMENTS:
            pins[_norm(m.group(1))] = m.group(2)
    missing = [n for n in FROM_REQUIREMENTS if _norm(n) not in pins]
    if missing:
        sys.exit(f"build.py: requirements.txt pins no exact version for {', '.join(missing)}")
    if platform.startswith("linux-") and "+" not in pins["torch"]:
        pins["torch"] += "+cpu"
    pins.update({_norm(k): v for k, v in DEPENDENCY_PINS.items()})
    return dict(sorted(pins.items()))


def _wheel_name_version(filename: str) -> tuple[str, str]:
    parts = filename[:-len(".whl")].split("-")
    return _norm(parts[0]), parts[1]


def fetch_wheels(platform: str) -> list[Path]:
    """The pinned wheels for ``platform`` in wheels/<platform>/, downloading only those missing."""
    pins = wheel_pins(platform)
    folder = WHEELS / platform
    folder.mkdir(parents=True, exist_ok=True)

    def present() -> dict[str, Path]:
        found = {}
        for w in sorted(folder.glob("*.whl")):
            name, version = _wheel_name_version(w.name)
            if pins.get(name) == version:
                found[name] = w
        return found

    have = present()
    todo = [f"{name}=={version}" for name, version in pins.items() if name not in have]
    if todo:
        cmd = [venv_python(), "-m", "pip", "download", "--disable-pip-version-check",
               "--only-binary=:all:", "--no-deps", "--python-version", "3.11",
               "--implementation", "cp", "--abi", "cp311", "-d", folder]
        for tag in PLATFORMS[platform]:
            cmd += ["--platform", tag]
        if run(cmd + todo) != 0:
            sys.exit(f"build.py: downloading wheels for {platform} failed")
        have = present()
    missing = sorted(set(pins) - set(have))
    if missing:
        sys.exit(f"build.py: no {platform} wheel for {', '.join(missing)} in {folder}")
    return sorted(have.values(), key=lambda w: w.name)


def package_files() -> list[str]:
    """Sorted paths (relative to diverse_parts/, "/"-separated) of the files that ship."""
    files, skipped = [], []
    for dirpath, dirnames, filenames in os.walk(PACKAGE):
        dirnames[:] = sorted(d for d in dirnames if d != "__pycache__" and not d.startswith("."))
        for f in sorted(filenames):
            rel = Path(dirpath, f).relative_to(PACKAGE).as_posix()
            if f.startswith(".") or not f.endswith(SHIP_SUFFIXES):
                skipped.append(rel)
            else:
                files.append(rel)
    for rel in skipped:
        if not rel.endswith(".pyc"):
            print(f"build.py: not shipped: diverse_parts/{rel}", flush=True)
    return sorted(files)


def _toml_list(key: str, items: list[str]) -> str:
    return f"{key} = [\n" + "".join(f'  "{i}",\n' for i in items) + "]\n"


def staged_manifest(platforms: list[str], wheels: list[str], paths: list[str]) -> str:
    """blender_manifest.toml with platforms and wheels (top level, before the first table) and
    [build] paths (the explicit file list) filled in."""
    text = MANIFEST.read_text()
    data = tomllib.loads(text)
    for key in ("platforms", "wheels", "build"):
        if key in data:
            sys.exit(f"build.py: {MANIFEST.name} must not set {key!r}: build.py zip writes it")
    generated = ("# Written by build.py zip.\n" + _toml_list("platforms", platforms)
                 + _toml_list("wheels", wheels) + "\n")
    lines = text.splitlines(keepends=True)
    at = next((i for i, ln in enumerate(lines) if ln.lstrip().startswith("[")), len(lines))
    out = "".join(lines[:at]) + generated + "".join(lines[at:])
    out = out.rstrip("\n") + "\n\n[build]\n" + _toml_list("paths", paths)
    tomllib.loads(out)  # still valid TOML
    return out


def _stage_file(src: Path | None, dst: Path, data: bytes | None = None) -> None:
    dst.parent.mkdir(parents=True, exist_ok=True)
    if data is None:
        shutil.copyfile(src, dst)
    else:
        dst.write_bytes(data)
    os.chmod(dst, 0o644)
    os.utime(dst, (FIXED_MTIME, FIXED_MTIME))


def bl_pkg_tool() -> tuple[Path, Path]:
    """blender_ext.py (Blender's extension build/validate tool) and Blender's valid tags, from the
    bpy package in .venv (found without importing bpy)."""
    out = subprocess.run([venv_python(), "-c", "import importlib.util as u; "
                          "print(u.find_spec('bpy').submodule_search_locations[0])"],
                         capture_output=True, text=True, check=True).stdout.strip()
    for scripts in sorted(Path(out).glob("*/scripts")):
        tool = scripts / "addons_core" / "bl_pkg" / "cli" / "blender_ext.py"
        tags = scripts / "modules" / "_bpy_internal" / "extensions" / "tags.py"
        if tool.is_file() and tags.is_file():
            return tool, tags
    sys.exit(f"build.py: no bl_pkg/cli/blender_ext.py in the bpy package at {out}")


def _uncommitted(paths: list[Path]) -> list[str]:
    """Files among ``paths`` that differ from git's HEAD (empty outside a git checkout)."""
    try:
        out = subprocess.run(["git", "status", "--porcelain", "--", *map(str, paths)], cwd=ROOT,
                             capture_output=True, text=True, timeout=60)
    except (OSError, subprocess.SubprocessError):
        return []
    return [ln[3:] for ln in out.stdout.splitlines()] if out.returncode == 0 else []


def build_zip(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="build.py zip", description="Build the extension zip.")
    parser.add_argument("--platform", default=DEFAULT_PLATFORM,
                        help=f"comma-separated Blender platforms ({', '.join(PLATFORMS)}); "
                             f"default {DEFAULT_PLATFORM}")
    parser.add_argument("--output-dir", default=str(ROOT / "dist"))
    args = parser.parse_args(argv)
    platforms = sorted({p.strip() for p in args.platform.split(",") if p.strip()})
    unknown = [p for p in platforms if p not in PLATFORMS]
    if unknown or not platforms:
        parser.error(f"unknown platform(s) {', '.join(unknown) or '(none)'}; "
                     f"supported: {', '.join(PLATFORMS)}")
    manifest = manifest_data()
    output_dir = Path(args.output_dir).resolve()
    output_dir.mkdir(parents=True, exist_ok=True)

    files = package_files()
    tool, tags = bl_pkg_tool()
    dirty = _uncommitted([PACKAGE, MANIFEST, REQUIREMENTS, Path(__file__)])
    if dirty:  # the zip is built from the working tree, not from HEAD
        print(f"build.py: warning: uncommitted changes go into the zip: {', '.join(dirty)}",
              flush=True)
    zips = []
    # One stage and one build per platform (not blender_ext.py's --split-platforms: with an
    # explicit [build] paths list it filters the wrong entries as wheels). Each zip's manifest
    # then names exactly its own platform and wheels.
    for platform in platforms:
        wheels = fetch_wheels(platform)
        zip_path = output_dir / f"{manifest['id']}-{manifest['version']}-{platform.replace('-', '_')}.zip"
        BUILD.mkdir(exist_ok=True)
        stage = Path(tempfile.mkdtemp(prefix="stage-", dir=BUILD))  # its name is not in the zip
        try:
            for rel in files:
                _stage_file(PACKAGE / rel, stage / rel)
            for w in wheels:
                _stage_file(w, stage / "wheels" / w.name)
            text = staged_manifest([platform], [f"./wheels/{w.name}" for w in wheels], files)
            _stage_file(None, stage / MANIFEST.name, text.encode())
            env = dict(os.environ, TZ="UTC")  # zip entries store local time: make it fixed
            rc = run([venv_python(), tool, "build", "--source-dir", stage,
                      "--output-filepath", zip_path, "--valid-tags", tags], env=env)
        finally:
            shutil.rmtree(stage, ignore_errors=True)
        if rc != 0:
            print(f"build.py: building {zip_path.name} failed", file=sys.stderr)
            return rc
        zips.append(zip_path)

    for z in zips:
        rc = run([venv_python(), tool, "validate", z, "--valid-tags", tags])
        if rc != 0:
            print(f"build.py: Blender's validator rejects {z}", file=sys.stderr)
            return rc
    for z in zips:
        with zipfile.ZipFile(z) as zf:
            n = len(zf.namelist())
        size = z.stat().st_size
        print(f"build.py: {z.relative_to(ROOT) if z.is_relative_to(ROOT) else z}: "
              f"{size:,} bytes ({size / 2**20:.1f} MiB), {n} files", flush=True)
    return 0


def main(argv: list[str]) -> int:
    if not argv or argv[0] in ("-h", "--help", "help"):
        print(__doc__)
        return 0
    cmd, rest = argv[0], argv[1:]
    if cmd not in ("setup", "test", "demo", "bench", "zip"):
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
    if cmd == "zip":
        return build_zip(rest)
    return 2


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
