"""Fixtures shared by every test: both backends. Shared scenes and helpers live in lpv_testing.py."""

from __future__ import annotations

import os
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from addon.engine.backends import CpuBackend, gpu_backend  # noqa: E402


@pytest.fixture(scope="session")
def cpu():
    return CpuBackend()


@pytest.fixture(scope="session")
def gpu():
    """The moderngl backend. CI sets LPV_REQUIRE_GPU=1 (Mesa llvmpipe is installed there), so a
    missing context fails the run instead of silently skipping every GPU test."""
    backend = gpu_backend()
    if backend is None:
        from addon.engine.gl import get_gpu

        reason = get_gpu()[1]
        if os.environ.get("LPV_REQUIRE_GPU"):
            pytest.fail(f"LPV_REQUIRE_GPU is set but no OpenGL 4.3 context: {reason}")
        pytest.skip(f"no OpenGL 4.3 context: {reason}")
    return backend
