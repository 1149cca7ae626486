"""Build the Blender extension zip: stage the add-on, bundle its wheels, validate and build with
Blender's own extension tool.

    .venv/bin/python tools/build_extension.py [--output-dir build/] [--no-download]

The staged extension (<output-dir>/stage/lpv_sun_bounce/) holds the contents of addon/ at its root
(addon/__init__.py becomes the extension's __init__.py; the add-on uses relative imports only),
shaders/ beside it (addon/engine/gl.py looks for <package>/shaders), README.md, wheels/ and a
generated blender_manifest.toml: the repository's manifest plus the `wheels` and `platforms` keys,
which this script owns. Only what users run is staged: the developer tools (tools/: this script,
the benchmarks, the accuracy tool, the main job, the ray-cast renderer) and tests/ stay out.

Wheels for the pinned versions in requirements.txt are downloaded once per platform into a cache
(build/wheels/<platform>/) and reused; --no-download uses the cache only. Blender's
blender_ext.py (shipped inside the bpy package) validates the staged folder and builds the zip, so
the checks are exactly the ones Blender applies, without a Blender binary.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import re
import shutil
import subprocess
import sys
import tomllib
from dataclasses import dataclass
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parent.parent
REQUIREMENTS = REPO_ROOT / "requirements.txt"
MANIFEST = REPO_ROOT / "blender_manifest.toml"
DEFAULT_OUTPUT_DIR = REPO_ROOT / "build"
DEFAULT_WHEEL_CACHE = REPO_ROOT / "build" / "wheels"

# Blender 4.2 through 5.0 embed CPython 3.11; wheels must match its ABI.
BLENDER_PYTHON_VERSION = "3.11"
BLENDER_PYTHON_ABI = "cp311"

# Blender platform -> pip --platform tags a wheel for it may carry. pip does not derive older
# manylinux tags from manylinux_2_28 (only from manylinux2014/2010), so they are listed; Blender
# 4.2+ needs glibc 2.28, so any of them runs. For macOS, pip expands macosx_11_0_<arch> to every
# older macOS version (10.16 down to 10.4) and to universal2; Blender 4.2+ needs macOS 11.2.
PLATFORM_WHEEL_TAGS: dict[str, tuple[str, ...]] = {
    "linux-x64": (
        "manylinux_2_28_x86_64",
        "manylinux_2_17_x86_64",
        "manylinux2014_x86_64",  # pip adds manylinux2010 and manylinux1
        "manylinux_2_5_x86_64",
    ),
    "windows-x64": ("win_amd64",),
    # macosx_13_0 after 11_0: a package with an 11.0 wheel gets it (Blender 4.2 runs on 11.2);
    # embreex 4.4 publishes 13.0 wheels only, which then run on macOS 13 and later (on older ones
    # the rays transport reports that Embree is unavailable).
    "macos-arm64": ("macosx_11_0_arm64", "macosx_13_0_arm64"),
    "macos-x64": ("macosx_11_0_x86_64", "macosx_13_0_x86_64"),
}

# The Python packages the extension bundles, spelled as in requirements.txt.
BUNDLED_PACKAGES = ("moderngl", "glcontext", "OpenEXR", "embreex")
# The GPU backend is optional at run time: addon/engine/gl.py imports moderngl lazily and the
# engine falls back to its numpy backend without it. A platform for which PyPI has no wheel of the
# pinned release (moderngl 5.13.0 and glcontext 3.1.0 publish none for macos-x64) still gets a
# working extension, so for these packages a missing wheel is reported, not fatal. OpenEXR writes
# the baked images, so every platform needs it.
OPTIONAL_PACKAGES = frozenset({"moderngl", "glcontext"})

# A file recording that PyPI has no wheel of a release for a platform, so that --no-download can
# tell "known to be unpublished" from "not downloaded yet".
UNAVAILABLE_SUFFIX = ".unavailable"


class BuildError(Exception):
    """A failure reported to the user as one line."""


@dataclass(frozen=True)
class Requirement:
    name: str
    version: str

    @property
    def pin(self) -> str:
        return f"{self.name}=={self.version}"

    @property
    def normalised_name(self) -> str:
        # Wheel file names use the PEP 503 normalised name with '_' ("OpenEXR" -> "openexr").
        return re.sub(r"[-_.]+", "_", self.name).lower()


def pinned_requirements(names: tuple[str, ...]) -> list[Requirement]:
    """The `name==version` pins of `names` in requirements.txt, the one place versions live."""
    pins: dict[str, str] = {}
    for line in REQUIREMENTS.read_text(encoding="utf-8").splitlines():
        line = line.split("#", 1)[0].strip()
        if "==" in line:
            name, version = (part.strip() for part in line.split("==", 1))
            pins[name.lower()] = version
    missing = [name for name in names if name.lower() not in pins]
    if missing:
        raise BuildError(f"requirements.txt pins no version of {', '.join(missing)}")
    return [Requirement(name, pins[name.lower()]) for name in names]


def cached_wheel(folder: Path, requirement: Requirement) -> Path | None:
    prefix = f"{requirement.normalised_name}-{requirement.version}-"
    matches = sorted(p for p in folder.glob("*.whl") if p.name.lower().startswith(prefix))
    if len(matches) > 1:
        raise BuildError(f"several cached wheels of {requirement.pin} in {folder}; delete all but one")
    return matches[0] if matches else None


def unavailable_marker(folder: Path, requirement: Requirement) -> Path:
    return folder / f"{requirement.normalised_name}-{requirement.version}{UNAVAILABLE_SUFFIX}"


def pip_download(requirement: Requirement, tags: tuple[str, ...], folder: Path) -> subprocess.CompletedProcess:
    command = [
        sys.executable, "-m", "pip", "download",
        "--only-binary=:all:", "--no-deps",
        "--python-version", BLENDER_PYTHON_VERSION,
        "--implementation", "cp",
        "--abi", BLENDER_PYTHON_ABI,
        *(arg for tag in tags for arg in ("--platform", tag)),
        "--dest", str(folder),
        requirement.pin,
    ]
    return subprocess.run(command, capture_output=True, text=True)


def last_line(text: str) -> str:
    lines = [line.strip() for line in text.splitlines() if line.strip()]
    return lines[-1] if lines else "(no output)"


def fetch_wheel(requirement: Requirement, platform: str, folder: Path, allow_download: bool) -> Path | None:
    """The cached or freshly downloaded wheel of `requirement` for `platform`; None if PyPI
    publishes none (recorded in the cache so later builds need not ask again)."""
    folder.mkdir(parents=True, exist_ok=True)
    wheel = cached_wheel(folder, requirement)
    if wheel is not None:
        return wheel
    marker = unavailable_marker(folder, requirement)
    if marker.exists():
        return None
    if not allow_download:
        raise BuildError(
            f"--no-download: no cached wheel of {requirement.pin} for {platform} in {folder}; "
            "run once without --no-download"
        )
    result = pip_download(requirement, PLATFORM_WHEEL_TAGS[platform], folder)
    output = result.stdout + result.stderr
    if result.returncode == 0:
        wheel = cached_wheel(folder, requirement)
        if wheel is None:
            raise BuildError(f"pip download of {requirement.pin} for {platform} left no wheel in {folder}")
        return wheel
    # pip says "No matching distribution" both when the release has no wheel for these tags and
    # when the index could not be reached (after "Retrying" warnings); only the first is recorded.
    if "No matching distribution found" in output and "Retrying" not in output:
        marker.write_text(last_line(output) + "\n", encoding="utf-8")
        return None
    raise BuildError(f"pip download of {requirement.pin} for {platform} failed: {last_line(output)}")


def collect_wheels(cache: Path, allow_download: bool) -> tuple[list[Path], list[str]]:
    """Every bundled wheel for every platform (one file may serve several platforms), and a note
    per optional package a platform has to do without."""
    wheels: list[Path] = []
    notes: list[str] = []
    for requirement in pinned_requirements(BUNDLED_PACKAGES):
        for platform in PLATFORM_WHEEL_TAGS:
            wheel = fetch_wheel(requirement, platform, cache / platform, allow_download)
            if wheel is None:
                if requirement.name not in OPTIONAL_PACKAGES:
                    raise BuildError(f"PyPI has no {platform} wheel of {requirement.pin}, which every platform needs")
                notes.append(f"no {platform} wheel of {requirement.pin} on PyPI: that platform uses the numpy backend")
            elif wheel.name not in {w.name for w in wheels}:
                wheels.append(wheel)
    return wheels, notes


def manifest_with_build_keys(manifest_text: str, wheel_names: list[str], platforms: list[str]) -> str:
    """The repository's manifest with `wheels` and `platforms` added. They must be top-level keys,
    so they go before the first [table] header (appending would put them inside [permissions]);
    editing the text rather than re-serialising keeps the manifest's comments."""
    existing = tomllib.loads(manifest_text)
    for key in ("wheels", "platforms"):
        if key in existing:
            raise BuildError(f"blender_manifest.toml sets {key!r}; the build script generates it, remove it")
    added = (
        "# Added by tools/build_extension.py.\n"
        f"platforms = {toml_string_array(platforms)}\n"
        f"wheels = {toml_string_array('./wheels/' + name for name in wheel_names)}\n\n"
    )
    lines = manifest_text.splitlines(keepends=True)
    first_table = next((i for i, line in enumerate(lines) if line.lstrip().startswith("[")), len(lines))
    text = "".join(lines[:first_table]) + added + "".join(lines[first_table:])
    generated = tomllib.loads(text)
    if generated.get("platforms") != platforms or len(generated.get("wheels", ())) != len(wheel_names):
        raise BuildError("could not add platforms and wheels as top-level keys of blender_manifest.toml")
    return text


def toml_string_array(items) -> str:
    # A JSON string of ASCII text is also a valid TOML basic string (same quotes and escapes).
    return "[" + ", ".join(json.dumps(item) for item in items) + "]"


def stage_extension(stage: Path, wheels: list[Path]) -> None:
    if stage.exists():
        shutil.rmtree(stage)
    ignore = shutil.ignore_patterns("__pycache__", "tests", "*.pyc")
    # addon/ becomes the package root; copytree refuses to merge, so a name clash with shaders/ or
    # wheels/ inside addon/ fails loudly instead of mixing files.
    shutil.copytree(REPO_ROOT / "addon", stage, ignore=ignore)
    shutil.copytree(REPO_ROOT / "shaders", stage / "shaders", ignore=ignore)
    shutil.copy2(REPO_ROOT / "README.md", stage / "README.md")
    (stage / "wheels").mkdir()
    for wheel in wheels:
        shutil.copy2(wheel, stage / "wheels" / wheel.name)
    manifest = manifest_with_build_keys(
        MANIFEST.read_text(encoding="utf-8"), [w.name for w in wheels], list(PLATFORM_WHEEL_TAGS)
    )
    (stage / MANIFEST.name).write_text(manifest, encoding="utf-8")


def blender_ext_cli() -> Path:
    """Blender's extension command-line tool inside the installed bpy package, found without
    importing bpy (which loads all of Blender)."""
    spec = importlib.util.find_spec("bpy")
    if spec is None or not spec.submodule_search_locations:
        raise BuildError("the bpy package is not installed (pip install -r requirements.txt)")
    for location in spec.submodule_search_locations:
        # <bpy>/<blender version>/scripts/addons_core/bl_pkg/cli/blender_ext.py
        found = sorted(Path(location).glob("*/scripts/addons_core/bl_pkg/cli/blender_ext.py"))
        if found:
            return found[-1]
    raise BuildError(f"blender_ext.py not found in the bpy package at {spec.submodule_search_locations}")


def run_blender_ext(cli: Path, *args: str) -> None:
    result = subprocess.run([sys.executable, str(cli), *args], capture_output=True, text=True)
    if result.returncode != 0:
        raise BuildError(f"blender_ext.py {args[0]} failed: {last_line(result.stdout + result.stderr)}")


def build(output_dir: Path, wheel_cache: Path, allow_download: bool) -> Path:
    manifest = tomllib.loads(MANIFEST.read_text(encoding="utf-8"))
    wheels, notes = collect_wheels(wheel_cache, allow_download)
    for note in notes:
        print(f"note: {note}")
    stage = output_dir / "stage" / manifest["id"]
    stage_extension(stage, wheels)
    cli = blender_ext_cli()
    run_blender_ext(cli, "validate", str(stage))
    output_dir.mkdir(parents=True, exist_ok=True)  # blender_ext.py build requires it to exist
    run_blender_ext(cli, "build", "--source-dir", str(stage), "--output-dir", str(output_dir))
    package = output_dir / f"{manifest['id']}-{manifest['version']}.zip"
    if not package.is_file():
        raise BuildError(f"blender_ext.py build reported success but {package} does not exist")
    return package


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--output-dir", type=Path, default=DEFAULT_OUTPUT_DIR, help="where the zip goes (default build/)")
    parser.add_argument("--wheel-cache", type=Path, default=DEFAULT_WHEEL_CACHE, help="downloaded wheels (default build/wheels/)")
    parser.add_argument("--no-download", action="store_true", help="use cached wheels only; fail if one is missing")
    args = parser.parse_args(argv)
    try:
        package = build(args.output_dir.resolve(), args.wheel_cache.resolve(), allow_download=not args.no_download)
    except BuildError as error:
        print(f"build_extension: {error}", file=sys.stderr)
        return 1
    print(f"{package} {package.stat().st_size / 2**20:.2f} MiB ({package.stat().st_size} bytes)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
