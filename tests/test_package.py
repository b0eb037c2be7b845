"""The package loads into Blender, registers and unregisters cleanly; layers stay apart."""
import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_register_unregister_twice():
    import bpy  # noqa: F401  (the real Blender module)
    import diverse_parts

    diverse_parts.register()
    try:
        import bpy as b
        assert hasattr(b.types.Scene, "diverse_parts")
        assert b.data.scenes.new("defaults").diverse_parts.count == 4  # a fresh scene's default
    finally:
        diverse_parts.unregister()
    diverse_parts.register()
    diverse_parts.unregister()
    import bpy as b
    assert not hasattr(b.types.Scene, "diverse_parts")


def _imports(path: Path) -> set[str]:
    tree = ast.parse(path.read_text(), filename=str(path))
    names = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(a.name.split(".")[0] for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module.split(".")[0])
    return names


def test_engine_never_imports_bpy_or_weights_tools():
    files = sorted((ROOT / "diverse_parts" / "engine").rglob("*.py"))
    assert files
    offenders = {str(f.relative_to(ROOT)): sorted(_imports(f) & {"bpy", "bmesh", "mathutils",
                                                             "weights_tools"})
                 for f in files}
    assert {k: v for k, v in offenders.items() if v} == {}


def test_package_imports_are_relative():
    for f in (ROOT / "diverse_parts").rglob("*.py"):
        assert "diverse_parts" not in _imports(f), f"{f}: use relative imports inside the package"


def test_manifest_is_valid_for_blender_4_2():
    import tomllib

    data = tomllib.loads((ROOT / "blender_manifest.toml").read_text())
    assert data["schema_version"] == "1.0.0"
    assert data["id"] == "diverse_parts"
    assert data["blender_version_min"] == "4.2.0"
    assert all(lic.startswith("SPDX:") for lic in data["license"])
