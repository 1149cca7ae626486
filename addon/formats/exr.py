"""The probes and planes images as EXR files: one RGBA float32 scanline image each, uncompressed
(OpenEXR module)."""

from __future__ import annotations

import numpy as np


def write_exr(path: str, rgba_bottom_up: np.ndarray) -> None:
    """Write a (height, width, 4) float atlas, rows from the bottom (Blender's image order).
    OSError when the file cannot be written."""
    import OpenEXR

    # Uncompressed: ZIP saved 12% of a 128^3 bake's atlases (94.7 MB against 107 MB; float SH
    # data hardly compresses) for 1.5 s of the write-back's 3.6 s (python -m tools.bench.blender).
    header = {"compression": OpenEXR.NO_COMPRESSION, "type": OpenEXR.scanlineimage}
    # EXR scanlines run top to bottom; Blender's pixel rows run bottom to top. For an atlas from
    # atlas.probes_image or planes_image (a bottom-up view of a top-down array) this is that array, not a copy.
    pixels = np.ascontiguousarray(rgba_bottom_up[::-1], dtype=np.float32)
    try:
        OpenEXR.File(header, {"RGBA": pixels}).write(path)
    except RuntimeError as exc:  # OpenEXR reports I/O failures (no folder, disk full) this way
        raise OSError(f"could not write {path}: {' '.join(str(exc).split())}") from exc


def read_exr(path: str) -> np.ndarray:
    """RGBA float32 (height, width, 4), rows from the bottom (the inverse of write_exr)."""
    import OpenEXR

    with OpenEXR.File(path) as exr:
        return np.ascontiguousarray(exr.channels()["RGBA"].pixels[::-1], dtype=np.float32)
