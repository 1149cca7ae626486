"""The extension zip: built by tools/build_extension.py (which runs Blender's own validator and
builder), laid out as Blender expects, and installable into Blender with its bundled wheels.

Blender runs in subprocesses because BLENDER_USER_RESOURCES must be set before bpy is imported,
and because Blender puts the extensions' wheel folder ahead of the virtual environment on sys.path
only at start-up: a fresh process is what a user gets after installing and restarting Blender.
The first build downloads the wheels from PyPI into build/wheels/; later builds reuse them.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tomllib
import zipfile
from pathlib import Path

import pytest

from blender_testing import EXIT_BEFORE_BLENDER_EXIT, sample_blend

ROOT = Path(__file__).resolve().parents[2]
EXTENSION_ID = "lpv_sun_bounce"
PLATFORMS = ["linux-x64", "windows-x64", "macos-arm64", "macos-x64"]
WHEEL_SITE_PACKAGES = Path("extensions", ".local", "lib", "python3.11", "site-packages")
BUNDLED_MODULES = ("moderngl", "glcontext", "OpenEXR", "embreex")

# Installs the zip given as argv[1] into the user folder BLENDER_USER_RESOURCES names and enables
# it, printing JSON. Enabling errors are reported rather than raised so that the test can show
# which step failed.
INSTALL_SCRIPT = r"""
import json, sys
import bpy
report = {"install_error": None}
try:
    bpy.ops.extensions.package_install_files(filepath=sys.argv[1], repo="user_default", enable_on_install=True)
except Exception as error:
    report["install_error"] = str(error)
report["addons"] = list(bpy.context.preferences.addons.keys())
print("REPORT " + json.dumps(report))
"""

# A fresh Blender process with the same user folder: imports the installed extension's engine and
# reports where its dependencies and shaders resolve from.
IMPORT_SCRIPT = r"""
import importlib, json, os
import bpy
engine = importlib.import_module("bl_ext.user_default.lpv_sun_bounce.engine")
gl = importlib.import_module("bl_ext.user_default.lpv_sun_bounce.engine.gl")
report = {"engine": engine.__file__, "modules": {}}
for name in ("moderngl", "glcontext", "OpenEXR", "embreex"):
    try:
        report["modules"][name] = importlib.import_module(name).__file__
    except ImportError as error:
        report["modules"][name] = "ImportError: " + str(error)
report["propagate_shader_lines"] = len(gl.load_shader_source("propagate.comp").splitlines())
report["gpu_error"] = gl.get_gpu()[1]
print("REPORT " + json.dumps(report))
"""


def run_blender(script: str, user_folder: Path, *args: str) -> dict:
    env = dict(os.environ, BLENDER_USER_RESOURCES=str(user_folder))
    result = subprocess.run(
        [sys.executable, "-c", script + EXIT_BEFORE_BLENDER_EXIT, *args], capture_output=True, text=True, env=env, cwd=user_folder, timeout=600
    )
    reports = [line for line in result.stdout.splitlines() if line.startswith("REPORT ")]
    assert result.returncode == 0 and reports, f"Blender subprocess failed:\n{result.stdout}\n{result.stderr}"
    return json.loads(reports[-1][len("REPORT "):])


def wheel_platforms(wheel_name: str) -> set[str]:
    """The Blender platforms a wheel file serves, from its platform tag (universal2 serves both
    Macs)."""
    platform_tag = wheel_name[: -len(".whl")].split("-")[-1]
    platforms = set()
    if "manylinux" in platform_tag and "x86_64" in platform_tag:
        platforms.add("linux-x64")
    if platform_tag == "win_amd64":
        platforms.add("windows-x64")
    if platform_tag.startswith("macosx"):
        if platform_tag.endswith(("arm64", "universal2")):
            platforms.add("macos-arm64")
        if platform_tag.endswith(("x86_64", "universal2")):
            platforms.add("macos-x64")
    return platforms


@pytest.fixture(scope="module")
def extension_zip(tmp_path_factory) -> Path:
    output_dir = tmp_path_factory.mktemp("extension")
    result = subprocess.run(
        [sys.executable, str(ROOT / "tools" / "build_extension.py"), "--output-dir", str(output_dir)],
        capture_output=True, text=True, timeout=900,
    )
    assert result.returncode == 0, f"build failed:\n{result.stdout}\n{result.stderr}"
    zips = list(output_dir.glob("*.zip"))
    assert len(zips) == 1, f"expected one zip in {output_dir}, found {zips}"
    assert str(zips[0]) in result.stdout, "the build script prints the zip's path"
    return zips[0]


@pytest.fixture(scope="module")
def zip_names(extension_zip) -> set[str]:
    with zipfile.ZipFile(extension_zip) as archive:
        return set(archive.namelist())


@pytest.fixture(scope="module")
def manifest(extension_zip) -> dict:
    with zipfile.ZipFile(extension_zip) as archive:
        return tomllib.loads(archive.read("blender_manifest.toml").decode("utf-8"))


@pytest.fixture(scope="module")
def user_folder(tmp_path_factory, extension_zip) -> tuple[Path, dict]:
    """A temporary Blender user folder with the extension installed; and the install report."""
    folder = tmp_path_factory.mktemp("blender_user")
    return folder, run_blender(INSTALL_SCRIPT, folder, str(extension_zip))


def test_zip_has_the_package_at_its_root(zip_names):
    assert {"__init__.py", "blender_manifest.toml", "README.md"} <= zip_names
    assert "engine/__init__.py" in zip_names and "blender/__init__.py" in zip_names
    assert any(name.startswith("engine/") and name.endswith(".py") for name in zip_names - {"engine/__init__.py"})
    assert any(name.startswith("shaders/") and name.endswith(".comp") for name in zip_names)
    assert not any("__pycache__" in name or name.endswith(".pyc") or "tests/" in name for name in zip_names)


# What only developers run (tools/: the benchmarks, the accuracy tool, the build scripts, the
# ray-cast renderer, the main job; and the tests) never goes into the zip.
DEVELOPER_ONLY = ("bench", "accuracy", "build_", "raycast", "main_job", "tools/", "tests/")


def test_zip_ships_no_developer_tools(zip_names):
    shipped = [name for name in sorted(zip_names) if any(word in name.lower() for word in DEVELOPER_ONLY)]
    assert not shipped, f"developer-only files in the extension zip: {shipped}"


def test_every_shader_is_bundled(zip_names):
    shaders = {f"shaders/{path.name}" for path in (ROOT / "shaders").iterdir() if path.is_file()}
    assert shaders <= zip_names


def test_manifest_lists_platforms_and_the_bundled_wheels(manifest, zip_names):
    assert manifest["id"] == EXTENSION_ID
    assert manifest["platforms"] == PLATFORMS
    bundled = {name for name in zip_names if name.startswith("wheels/") and name.endswith(".whl")}
    assert {wheel.removeprefix("./") for wheel in manifest["wheels"]} == bundled


def test_each_platform_gets_its_wheels(manifest):
    wheel_names = [wheel.rsplit("/", 1)[-1] for wheel in manifest["wheels"]]
    for platform in PLATFORMS:
        packages = {name.split("-")[0] for name in wheel_names if platform in wheel_platforms(name)}
        # OpenEXR writes the baked images and embreex traces the rays transport on the CPU, so
        # every platform needs them. moderngl 5.13.0 and glcontext 3.1.0 publish no macOS x86-64
        # wheels; there the engine uses its numpy backend.
        expected = {"openexr", "embreex"} if platform == "macos-x64" else {"openexr", "embreex", "moderngl", "glcontext"}
        assert packages == expected, f"{platform}: {sorted(packages)}"


def test_extension_installs(user_folder):
    folder, _ = user_folder
    installed = folder / "extensions" / "user_default" / EXTENSION_ID
    assert (installed / "__init__.py").is_file()
    assert (installed / "blender_manifest.toml").is_file()
    assert list((installed / "shaders").glob("*.comp"))


def test_extension_enables(user_folder):
    _, report = user_folder
    assert report["install_error"] is None, f"enabling failed: {report['install_error']}"
    assert any(key.endswith(EXTENSION_ID) for key in report["addons"]), report["addons"]


def test_engine_resolves_dependencies_from_the_bundled_wheels(user_folder):
    folder, install_report = user_folder
    site_packages = folder / WHEEL_SITE_PACKAGES
    # Blender extracts an extension's wheels only once the extension is enabled (and removes them
    # again when enabling fails), so a register() error shows up here too.
    assert site_packages.is_dir() and any(site_packages.iterdir()), (
        f"no wheels extracted into {site_packages}; install error: {install_report['install_error']}"
    )
    report = run_blender(IMPORT_SCRIPT, folder)
    assert Path(report["engine"]).is_relative_to(folder / "extensions" / "user_default" / EXTENSION_ID)
    for name in BUNDLED_MODULES:
        assert Path(report["modules"][name]).is_relative_to(site_packages), f"{name}: {report['modules'][name]}"
    assert report["propagate_shader_lines"] > 0
    if os.environ.get("LPV_REQUIRE_GPU"):
        assert report["gpu_error"] is None, f"no OpenGL 4.3 context from the bundled moderngl: {report['gpu_error']}"


# A fresh Blender process with the extension installed: opens a sample scene and bakes it through
# the installed extension's operator, reporting what the bake left in the file.
BAKE_SCRIPT = r"""
import importlib, json, sys
import bpy
bpy.ops.wm.open_mainfile(filepath=sys.argv[1])
extension = importlib.import_module("bl_ext.user_default.lpv_sun_bounce")
if not hasattr(bpy.types, "LPV_OT_bake"):
    extension.register()  # enabled in the preferences, but a module process does not load them
scene = bpy.context.scene
scene.lpv.output_dir = sys.argv[2]
scene.lpv.resolution, scene.lpv.iterations, scene.lpv.rsm_size = 12, 8, 128
scene.lpv.probe_budget, scene.lpv.rays_auto, scene.lpv.rays = 3000, False, 32  # a small rays bake
result = bpy.ops.lpv.bake()
moderngl = sys.modules.get("moderngl")
embreex = sys.modules.get("embreex")
print("REPORT " + json.dumps({
    "result": sorted(result),
    "node_groups": [g.name for g in bpy.data.node_groups],
    "images": sorted(i.name for i in bpy.data.images),
    "objects": sorted(o.name for o in bpy.data.objects),
    "backend": json.loads(scene.lpv.last_report)["backend"],
    "moderngl": moderngl.__file__ if moderngl else None,
    "embreex": embreex.__file__ if embreex else None,
    "transport": json.loads(scene.lpv.last_report).get("transport"),
}))
"""


def test_installed_extension_bakes_a_sample_scene(user_folder, tmp_path):
    folder, _ = user_folder
    blend = sample_blend(ROOT / "sample_scenes" / "cornell_open.blend")
    report = run_blender(BAKE_SCRIPT, folder, str(blend), str(tmp_path / "lpv") + "/")
    assert report["result"] == ["FINISHED"]
    assert "LPV Indirect" in report["node_groups"] and "LPV Volume" in report["objects"]
    assert {"LPV Probes", "LPV Planes"} <= set(report["images"])  # the rays transport's probes and surfaces
    assert report["transport"] == "rays"
    if report["backend"] == "cpu":  # the rays were traced by the Embree the zip brought
        assert Path(report["embreex"]).is_relative_to(folder / WHEEL_SITE_PACKAGES)
    assert list((tmp_path / "lpv").glob("*.exr")) and list((tmp_path / "lpv").glob("*.vdb"))
    if report["backend"] == "gpu":  # the GPU backend ran on the moderngl the zip brought
        assert Path(report["moderngl"]).is_relative_to(folder / WHEEL_SITE_PACKAGES)
