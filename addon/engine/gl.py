"""The GPU backend's OpenGL context and shader programs.

moderngl is imported lazily: `import addon.engine` works without it, and a machine without an
OpenGL 4.3 context gets the numpy backend with the reason recorded. The context is created once per
process (EGL on Linux, so no display is needed; the platform default elsewhere) and cached, as is
the outcome of a failed attempt."""

from __future__ import annotations

import os
import sys
import threading
from pathlib import Path
from typing import Optional

REQUIRED_GL = 430  # compute shaders and shader storage buffers
LOCAL_SIZE = (4, 4, 4)  # the work-group size of every compute shader over the grid


def dispatch_size(dims) -> tuple[int, int, int]:
    """Work groups that cover a grid of `dims` (x, y, z) cells."""
    return tuple(-(-int(n) // size) for n, size in zip(dims, LOCAL_SIZE))


def shader_dirs() -> list[Path]:
    here = Path(__file__).resolve().parent
    # Repository layout: <root>/addon/engine -> <root>/shaders; the extension zip puts shaders/
    # beside the package's __init__.py.
    return [here.parent.parent / "shaders", here.parent / "shaders"]


def load_shader_source(name: str) -> str:
    for folder in shader_dirs():
        path = folder / name
        if path.is_file():
            return path.read_text(encoding="utf-8")
    raise FileNotFoundError(f"shader {name!r} not found in {[str(d) for d in shader_dirs()]}")


class GpuContext:
    """One standalone moderngl context and the programs compiled in it."""

    def __init__(self) -> None:
        import moderngl

        self.moderngl = moderngl
        kwargs = {"require": REQUIRED_GL}
        if sys.platform.startswith("linux"):
            kwargs["backend"] = "egl"
        self.ctx = moderngl.create_standalone_context(**kwargs)
        if self.ctx.version_code < REQUIRED_GL:
            version = self.ctx.version_code
            self.ctx.release()
            raise RuntimeError(f"OpenGL {version // 100}.{version % 100 // 10} has no compute shaders (need 4.3)")
        self.renderer = self.ctx.info.get("GL_RENDERER", "unknown")
        self.version = self.ctx.info.get("GL_VERSION", "unknown")
        self._programs: dict = {}

    def program(self, vertex: str, fragment: str):
        key = (vertex, fragment)
        if key not in self._programs:
            self._programs[key] = self.ctx.program(
                vertex_shader=load_shader_source(vertex), fragment_shader=load_shader_source(fragment)
            )
        return self._programs[key]

    def compute(self, name: str):
        key = (name,)
        if key not in self._programs:
            self._programs[key] = self.ctx.compute_shader(load_shader_source(name))
        return self._programs[key]

    def describe(self) -> str:
        return f"{self.renderer} ({self.version})"


_lock = threading.Lock()
_context: Optional[GpuContext] = None
_failure: Optional[str] = None


def get_gpu() -> tuple[Optional[GpuContext], Optional[str]]:
    """(context, None) where an OpenGL 4.3 context can be had, else (None, reason). Cached.
    LPV_DISABLE_GPU=1 in the environment forces the numpy backend (to test the fallback)."""
    global _context, _failure
    with _lock:
        if _context is not None or _failure is not None:
            return _context, _failure
        if os.environ.get("LPV_DISABLE_GPU"):
            _failure = "the GPU backend is disabled by LPV_DISABLE_GPU"
            return None, _failure
        try:
            _context = GpuContext()
        except Exception as exc:  # no moderngl, no driver, no 4.3: all mean "use numpy"
            _failure = f"no OpenGL {REQUIRED_GL // 100}.{REQUIRED_GL % 100 // 10} context: {type(exc).__name__}: {exc}".strip()
        return _context, _failure
