"""The GPU backend's OpenGL context and shader programs.

moderngl is imported lazily: `import addon.engine` works without it, and a machine without an
OpenGL 4.3 context gets the numpy backend with the reason recorded. The context is created once per
process (EGL on Linux, so no display is needed; the platform default elsewhere) and cached, as is
the outcome of a failed attempt."""

from __future__ import annotations

import os
import struct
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
    """The shader's text, with each `#include "file"` line replaced by that file (GLSL has no
    includes of its own; shared code such as fixed_point.glsl lives in one place)."""
    for folder in shader_dirs():
        path = folder / name
        if path.is_file():
            lines = path.read_text(encoding="utf-8").splitlines()
            out = []
            for line in lines:
                stripped = line.strip()
                if stripped.startswith("#include"):
                    out.append(load_shader_source(stripped.split('"')[1]))
                else:
                    out.append(line)
            return "\n".join(out) + "\n"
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

    def compute(self, name: str, defines: tuple[str, ...] = ()):
        """The compute shader `name`, compiled once per set of `defines` (each becomes a
        `#define` line after the #version line: variants of one source, not copies)."""
        key = (name,) + tuple(defines)
        if key not in self._programs:
            version, _, body = load_shader_source(name).partition("\n")
            lines = [version] + [f"#define {d}" for d in defines] + [body]
            self._programs[key] = self.ctx.compute_shader("\n".join(lines))
        return self._programs[key]

    def describe(self) -> str:
        return f"{self.renderer} ({self.version})"


_lock = threading.Lock()
_per_thread = threading.local()  # an OpenGL context is current in one thread: one context per thread
_failure: Optional[str] = None


def get_gpu() -> tuple[Optional[GpuContext], Optional[str]]:
    """(context, None) where an OpenGL 4.3 context can be had, else (None, reason). The context is
    created once per thread and cached (the add-on bakes on a worker thread, tests on the main
    one); a failure is cached for the process. LPV_DISABLE_GPU=1 in the environment forces the
    numpy backend (to test the fallback)."""
    global _failure
    context = getattr(_per_thread, "context", None)
    if context is not None:
        return context, None
    with _lock:
        if _failure is not None:
            return None, _failure
        if os.environ.get("LPV_DISABLE_GPU"):
            _failure = "the GPU backend is disabled by LPV_DISABLE_GPU"
            return None, _failure
        try:
            _per_thread.context = GpuContext()
        except Exception as exc:  # no moderngl, no driver, no 4.3: all mean "use numpy"
            _failure = f"no OpenGL {REQUIRED_GL // 100}.{REQUIRED_GL % 100 // 10} context: {type(exc).__name__}: {exc}".strip()
            return None, _failure
        return _per_thread.context, None


class FixedPointSum:
    """GPU counters for exact, order-independent sums (shaders/fixed_point.glsl): `coefficients`
    rows of `slots` sums each. The quantum q is chosen from an upper bound on the magnitude of any
    single contribution and the number of contributions N: q = max(N, 2^10) * bound / 2^62, so no
    sum can exceed 2^62 quanta (no overflow of the signed 64-bit counter), and one contribution
    needs at most 2^52 quanta (exact in the double the shader rounds in). Each contribution is
    rounded to the nearest quantum, so a sum of n contributions is off by at most n q / 2: for
    N = 2^24 (a 4096^2 RSM) that is 2^-15 of one contribution's bound, far below float32 rounding."""

    def __init__(self, gpu, coefficients: int, slots: int, bound: float, contributions: int):
        self.gpu = gpu
        self.coefficients = coefficients
        self.slots = slots
        bound = float(bound) if bound > 0.0 else 1.0
        quantum = max(int(contributions), 1 << 10) * bound / float(1 << 62)
        # The shaders hold the quantum as a float32 uniform: keep it a normal float32 (a dim sun on
        # tiny cells would otherwise flush it to zero and divide by it), and use the float32 value
        # here too so that read_slots agrees with the shader. Raising it only coarsens the sums
        # (fewer quanta, no overflow); at the floor a contribution of 1e-30 is still 1e8 quanta.
        # Rounding to float32 moves it by 6e-8 relative, well inside the 2^62 headroom.
        tiny = 1.1754943508222875e-38  # smallest normal float32
        self.quantum = float(struct.unpack("f", struct.pack("f", max(quantum, tiny)))[0])
        self.counters = gpu.ctx.buffer(reserve=8 * coefficients * slots)
        self.counters.clear()

    def bind(self, prog) -> None:
        """Bind the counters at binding 0 and set the quantum, for a shader that includes
        fixed_point.glsl."""
        self.counters.bind_to_storage_buffer(0)
        prog["quantum"].value = self.quantum

    def resolve(self, values_per_coefficient: int):
        """A float32 buffer of coefficients x values_per_coefficient: the first values of each
        row of sums (the rest of a row are extra slots the caller reads with `read_slots`)."""
        count = self.coefficients * values_per_coefficient
        out = self.gpu.ctx.buffer(reserve=max(4 * count, 4))
        prog = self.gpu.compute("resolve_fixed_point.comp")
        prog["quantum"].value = self.quantum
        prog["values_per_coefficient"].value = values_per_coefficient
        prog["slots_per_coefficient"].value = self.slots
        prog["coefficient_count"].value = self.coefficients
        self.counters.bind_to_storage_buffer(0)
        out.bind_to_storage_buffer(1)
        groups = -(-count // 64)
        for first in range(0, groups, 65535):
            prog["first_group"].value = first
            prog.run(min(65535, groups - first))
        return out

    def read_slots(self, slot_indices):
        """The sums in the given slots (coefficient * slots + slot), float64, read on the CPU."""
        import numpy as np

        words = np.frombuffer(self.counters.read(), dtype=np.uint32).reshape(-1, 2)[np.asarray(slot_indices)]
        return (words[:, 1].astype(np.int32).astype(np.float64) * 4294967296.0 + words[:, 0]) * self.quantum

    def release(self) -> None:
        self.counters.release()
