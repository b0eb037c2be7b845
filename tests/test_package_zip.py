"""The installable extension zip (``python3 build.py zip``): Blender's validator accepts it, two
builds give identical contents, and it installs, enables, suggests, disables and uninstalls in a
fresh user extension repository of the ``bpy`` module, writing nothing outside its user dir.

The slow tests build the linux-x64 zip twice (fetching the pinned wheels into wheels/ the first
time) and install it once. Installing extracts every wheel of the zip (torch included, about
1 GB) into the sandbox's extensions/.local: Blender 5.0 has no option to skip or reuse modules
that are importable already, and the point of the test is that the add-on runs on the zip's own
wheels: while it runs, imports of the wheels' modules from anywhere else (e.g. this .venv) fail.
"""
from __future__ import annotations

import hashlib
import importlib.util
import io
import json
import os
import platform
import subprocess
import sys
import time
import tomllib
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
MANIFEST = tomllib.loads((ROOT / "blender_manifest.toml").read_text())
ZIP_NAME = f"{MANIFEST['id']}-{MANIFEST['version']}-linux_x64.zip"
ON_LINUX_X64 = sys.platform.startswith("linux") and platform.machine() in ("x86_64", "AMD64")
BUILD_TIMEOUT = 3600


def _load(name: str, path: Path):
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


build = _load("dp_build_script", ROOT / "build.py")  # standard library only; main() not run


@pytest.fixture(scope="module")
def blender_ext():
    """Blender's extension tool (bl_pkg/cli/blender_ext.py from the bpy package)."""
    tool, _tags = build.bl_pkg_tool()
    return _load("blender_ext", tool)


# ---- quick -----------------------------------------------------------------------------------

def test_source_manifest_passes_blenders_strict_checks(blender_ext):
    got = blender_ext.pkg_manifest_from_dict_and_validate_all_errros(
        dict(MANIFEST), from_repo=False, strict=True)
    assert not isinstance(got, list), got  # a list holds the errors
    assert got.version == MANIFEST["version"]


def test_staged_manifest_adds_platforms_wheels_and_paths(blender_ext):
    wheels = ["./wheels/torch-2.13.0+cpu-cp311-cp311-manylinux_2_28_x86_64.whl",
              "./wheels/sympy-1.14.0-py3-none-any.whl"]
    text = build.staged_manifest(["linux-x64"], wheels, ["__init__.py", "api.py"])
    data = tomllib.loads(text)
    assert data["platforms"] == ["linux-x64"] and data["wheels"] == wheels
    assert data["build"]["paths"] == ["__init__.py", "api.py"]
    assert data["permissions"] == MANIFEST["permissions"]  # still its own table
    del data["build"]
    got = blender_ext.pkg_manifest_from_dict_and_validate_all_errros(data, from_repo=False,
                                                                     strict=True)
    assert not isinstance(got, list), got


def test_shipped_files_are_the_package_and_its_weights():
    files = build.package_files()
    assert files == sorted(files)
    assert "__init__.py" in files and "blender/panels.py" in files
    for category in ("chair", "airplane", "guitar"):
        assert f"weights/{category}/manifest.json" in files
    assert not [f for f in files if "__pycache__" in f or f.endswith(".pyc")]
    pins = build.wheel_pins("linux-x64")
    assert "numpy" not in pins  # Blender bundles numpy
    assert pins["torch"].endswith("+cpu")
    assert {"torch", "scipy", "scikit_image", "safetensors"} <= set(pins)


# ---- the zip ---------------------------------------------------------------------------------

def _build(out_dir: Path) -> tuple[Path, str]:
    t0 = time.monotonic()
    proc = subprocess.run([sys.executable, str(ROOT / "build.py"), "zip", "--output-dir",
                           str(out_dir)], cwd=ROOT, capture_output=True, text=True,
                          timeout=BUILD_TIMEOUT)
    log = proc.stdout + proc.stderr
    assert proc.returncode == 0, log[-4000:]
    print(f"build.py zip: {time.monotonic() - t0:.0f} s")
    return out_dir / ZIP_NAME, log


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    """Two builds of the linux-x64 zip from the same tree."""
    if not ON_LINUX_X64:
        pytest.skip("the install test needs the linux-x64 wheels' platform")
    a, log_a = _build(tmp_path_factory.mktemp("zip_a"))
    b, _ = _build(tmp_path_factory.mktemp("zip_b"))
    yield a, b, log_a
    for z in (a, b):  # ~290 MiB each: do not leave them in pytest's kept temp dirs
        z.unlink(missing_ok=True)


def _members(path: Path) -> list[tuple]:
    with zipfile.ZipFile(path) as zf:
        return [(i.filename, i.date_time, i.external_attr, i.compress_type,
                 hashlib.sha256(zf.read(i)).hexdigest()) for i in zf.infolist()]


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


@pytest.mark.slow
def test_zip_is_accepted_by_blenders_validator(built, blender_ext):
    zip_path, _, log = built
    assert f'Success parsing TOML in "{zip_path}"' in log  # build.py ran the validator
    tool, tags = build.bl_pkg_tool()
    proc = subprocess.run([sys.executable, str(tool), "validate", str(zip_path),
                           "--valid-tags", str(tags)], capture_output=True, text=True)
    assert proc.returncode == 0 and "Success" in proc.stdout, proc.stdout + proc.stderr
    print(f"{zip_path.name}: {zip_path.stat().st_size:,} bytes")

    with zipfile.ZipFile(zip_path) as zf:
        names = zf.namelist()
        manifest = tomllib.loads(zf.read("blender_manifest.toml").decode())
    assert manifest["version"] == MANIFEST["version"] and manifest["platforms"] == ["linux-x64"]
    files = build.package_files()
    wheels = [w.removeprefix("./") for w in manifest["wheels"]]
    # In a fixed order: the manifest, the package's files (sorted), the wheels (sorted).
    assert names == ["blender_manifest.toml", *files, *wheels]
    assert wheels == sorted(wheels)
    pinned = build.wheel_pins("linux-x64")
    assert sorted(build._wheel_name_version(Path(w).name) for w in wheels) == sorted(pinned.items())
    assert not [n for n in names if n.split("/")[0] in ("tests", "weights_tools", "docs", "data",
                                                        "runs", "diverse_parts", "build.py")]
    assert "__init__.py" in names and "weights/chair/manifest.json" in names


@pytest.mark.slow
def test_two_builds_have_identical_contents(built):
    a, b, _ = built
    assert _members(a) == _members(b)
    assert _sha256(a) == _sha256(b)  # byte for byte, too


# The installed copy's check, run in a fresh process of the bpy module (see the module docstring).
INSTALL_CHECK = r'''
import importlib, importlib.abc, importlib.machinery, json, os, sys, time

zip_path, sandbox, blocked = sys.argv[1], os.path.realpath(sys.argv[2]), set(json.loads(sys.argv[3]))
user = os.environ["BLENDER_USER_RESOURCES"]
site = os.path.join(user, "extensions", ".local", "lib", "python%d.%d" % sys.version_info[:2],
                    "site-packages")
outside = []  # Python-level writes outside the sandbox (the audit hook sees every open/rename)
seen = [0]  # all writes the hook saw (it works: installing writes thousands of files)
WRITE = os.O_WRONLY | os.O_RDWR | os.O_CREAT | os.O_APPEND | os.O_TRUNC
PATH_EVENTS = {"os.mkdir": (0,), "os.remove": (0,), "os.rmdir": (0,), "os.rename": (0, 1),
               "os.link": (1,), "os.symlink": (1,), "os.truncate": (0,), "os.chmod": (0,),
               "os.utime": (0,), "shutil.rmtree": (0,), "shutil.copyfile": (1,),
               "shutil.move": (0, 1)}


def _is_outside(path):
    if isinstance(path, int) or path is None:
        return False
    p = os.path.realpath(os.fsdecode(path))
    return not (p == sandbox or p.startswith(sandbox + os.sep) or p.startswith("/dev/"))


def audit(event, args):
    try:
        if event == "open":
            path, mode, flags = args
            writing = any(c in mode for c in "wax+") if isinstance(mode, str) else bool(
                flags & WRITE)
            if writing:
                seen[0] += 1
                if _is_outside(path):
                    outside.append([event, os.fsdecode(path)])
        elif event in PATH_EVENTS:
            seen[0] += 1
            for i in PATH_EVENTS[event]:
                if _is_outside(args[i]):
                    outside.append([event, os.fsdecode(args[i])])
    except Exception:  # never break the program being audited
        pass


class OnlyFromTheZip(importlib.abc.MetaPathFinder):
    """The wheels' modules may only come from the extensions' site-packages; the checkout's
    packages not at all."""

    def find_spec(self, name, path=None, target=None):
        if "." in name:
            return None
        if name in ("diverse_parts", "weights_tools"):
            raise ModuleNotFoundError(f"{name} must not be importable here")
        if name in blocked:
            spec = importlib.machinery.PathFinder.find_spec(name, [site])
            if spec is None:
                raise ModuleNotFoundError(f"{name}: not installed from the zip's wheels")
            return spec
        return None


sys.addaudithook(audit)
sys.meta_path.insert(0, OnlyFromTheZip())
report = {}
t0 = time.monotonic()
import bpy

prefs = bpy.context.preferences
report["extensions_dir"] = bpy.utils.user_resource("EXTENSIONS")
bpy.ops.preferences.extension_repo_add(name="dp_test", type="LOCAL")
repo = prefs.extensions.repos[-1]
report["repo"] = [repo.module, repo.directory]
report["repo_empty_before"] = not os.path.exists(repo.directory) or os.listdir(repo.directory) == []

t = time.monotonic()
result = bpy.ops.extensions.package_install_files(filepath=zip_path, repo=repo.module,
                                                  enable_on_install=True)
report["install"] = [sorted(result), round(time.monotonic() - t, 1)]
pkg = f"bl_ext.{repo.module}.diverse_parts"
report["enabled"] = pkg in prefs.addons
report["module_file"] = sys.modules[pkg].__file__
report["registered"] = hasattr(bpy.types.Scene, "diverse_parts")

api = importlib.import_module(pkg + ".api")
session = importlib.import_module(pkg + ".engine.session")
preferences = importlib.import_module(pkg + ".blender.preferences")
report["shipped_weights"] = str(session.SHIPPED_WEIGHTS)
report["user_weights_dir"] = preferences.session_options()["weights_dir"]
for obj in list(bpy.data.objects):
    bpy.data.objects.remove(obj)
bpy.ops.mesh.primitive_cube_add(size=1.0)
cube = bpy.context.active_object
t = time.monotonic()
suggestions = api.suggest([cube], n=2, model="cimle", seed=0, category="chair")
report["suggest_s"] = round(time.monotonic() - t, 1)
report["suggestions"] = [[o.name, len(o.data.vertices), len(o.data.polygons)] for o in suggestions]
report["third_party"] = {m: sys.modules[m].__file__ for m in ("torch", "scipy", "skimage",
                                                                "safetensors") if m in sys.modules}
report["user_dir"] = bpy.utils.extension_path_user(pkg, create=False)

t = time.monotonic()
result = bpy.ops.preferences.addon_disable(module=pkg)
report["disable"] = sorted(result)
report["enabled_after_disable"] = pkg in prefs.addons
report["registered_after_disable"] = hasattr(bpy.types.Scene, "diverse_parts")
result = bpy.ops.extensions.package_uninstall(repo_directory=repo.directory, pkg_id="diverse_parts")
report["uninstall"] = [sorted(result), round(time.monotonic() - t, 1)]
report["repo_after_uninstall"] = sorted(os.listdir(repo.directory))
report["site_after_uninstall"] = sorted(os.listdir(site)) if os.path.isdir(site) else []
report["user_dir_exists_after_uninstall"] = os.path.exists(report["user_dir"])
index = [r.module for r in prefs.extensions.repos].index(repo.module)
report["repo_remove"] = sorted(bpy.ops.preferences.extension_repo_remove(index=index,
                                                                         remove_files=True))
report["repo_dir_exists_after_remove"] = os.path.exists(repo.directory)
report["total_s"] = round(time.monotonic() - t0, 1)
report["writes_seen"] = seen[0]
report["writes_outside_sandbox"] = outside
print("REPORT " + json.dumps(report), flush=True)
'''


def _wheel_top_level_names(zip_path: Path) -> list[str]:
    """Top-level importable names the zip's wheels provide (torch, PIL, skimage, ...)."""
    names = set()
    with zipfile.ZipFile(zip_path) as zf:
        for member in zf.namelist():
            if not member.endswith(".whl"):
                continue
            with zipfile.ZipFile(io.BytesIO(zf.read(member))) as wheel:
                for entry in wheel.namelist():
                    top = entry.split("/")[0]
                    if top.endswith((".dist-info", ".data", ".libs", ".pth")):
                        continue
                    names.add(top if "/" in entry else top.split(".")[0])
    return sorted(names)


def _files_under(path: Path) -> list[str]:
    return sorted(str(p.relative_to(path)) for p in path.rglob("*") if not p.is_dir())


@pytest.mark.slow
def test_installed_zip_enables_suggests_and_uninstalls_cleanly(built, tmp_path):
    zip_path = built[0]
    sandbox = tmp_path / "sandbox"
    user, home, tmp = sandbox / "user", sandbox / "home", sandbox / "tmp"
    for d in (user, home, tmp):
        d.mkdir(parents=True)
    script = tmp_path / "install_check.py"
    script.write_text(INSTALL_CHECK)
    env = {k: v for k, v in os.environ.items()
           if not k.startswith(("BLENDER_USER_", "XDG_", "PYTHON", "DIVERSE_PARTS_"))}
    env.update(BLENDER_USER_RESOURCES=str(user), HOME=str(home), TMPDIR=str(tmp),
               PYTHONNOUSERSITE="1", PYTHONDONTWRITEBYTECODE="1",
               OMP_NUM_THREADS=os.environ.get("OMP_NUM_THREADS", "2"))
    blocked = _wheel_top_level_names(zip_path)
    assert {"torch", "scipy", "skimage", "safetensors", "PIL", "sympy"} <= set(blocked)
    assert "numpy" not in blocked

    t0 = time.monotonic()
    proc = subprocess.run([sys.executable, str(script), str(zip_path), str(sandbox),
                           json.dumps(blocked)], cwd=sandbox, env=env, capture_output=True,
                          text=True, timeout=BUILD_TIMEOUT)
    out = proc.stdout + proc.stderr
    assert proc.returncode == 0, out[-6000:]
    line = [ln for ln in proc.stdout.splitlines() if ln.startswith("REPORT ")]
    assert line, out[-6000:]
    r = json.loads(line[-1][len("REPORT "):])
    print(f"install check: {time.monotonic() - t0:.0f} s;", json.dumps(r, indent=1))

    extensions = os.path.realpath(user / "extensions")
    repo_dir = os.path.join(extensions, "dp_test")
    assert os.path.realpath(r["extensions_dir"]) == extensions
    assert r["repo"] == ["dp_test", repo_dir] and r["repo_empty_before"]
    assert r["install"][0] == ["FINISHED"] and r["enabled"] and r["registered"]
    assert r["module_file"] == os.path.join(repo_dir, "diverse_parts", "__init__.py")
    # Weights from inside the installed copy; the user folder under extension_path_user.
    assert r["shipped_weights"] == os.path.join(repo_dir, "diverse_parts", "weights")
    assert r["user_weights_dir"] == os.path.join(extensions, ".user", "dp_test", "diverse_parts",
                                                 "weights")
    assert len(r["suggestions"]) == 2 and all(v > 0 and f > 0 for _, v, f in r["suggestions"])
    site = os.path.join(extensions, ".local", "lib", "python3.11", "site-packages")
    assert set(r["third_party"]) == {"torch", "scipy", "skimage", "safetensors"}
    assert all(f.startswith(site + os.sep) for f in r["third_party"].values()), r["third_party"]
    # Disabled, uninstalled, the wheels and the user folder removed, the repository removed.
    assert r["disable"] == ["FINISHED"] and not r["enabled_after_disable"]
    assert not r["registered_after_disable"]
    assert r["uninstall"][0] == ["FINISHED"]
    assert "diverse_parts" not in r["repo_after_uninstall"]
    assert r["site_after_uninstall"] == []
    assert not r["user_dir_exists_after_uninstall"]
    assert r["repo_remove"] == ["FINISHED"] and not r["repo_dir_exists_after_remove"]
    # Nothing written outside the sandbox (Python level), nothing left in its home or temp dir,
    # and nothing of the extension left in the user dir.
    assert r["writes_seen"] > 1000 and r["writes_outside_sandbox"] == []
    assert _files_under(home) == [] and _files_under(tmp) == []
    left = _files_under(user)
    assert not [f for f in left if "diverse_parts" in f or "dp_test" in f], left
    assert not [f for f in left if f.endswith((".whl", ".py", ".so", ".safetensors"))], left
