"""The README's before/after picture, composed from the main job's renders of one sample scene.

    bash tools/main_job.sh --scene cornell_open          # writes out/cornell_open_before.png, _after.png
    .venv/bin/python -m tools.readme_picture [--scene cornell_open] [--input-dir out]
                                             [--output docs/images/before_after.png] [--width 640]

Puts <scene>_before.png ("no bounce light") and <scene>_after.png ("with LPV bake") side by side,
each labelled, about `--width` pixels wide in all, and writes a PNG. Where the full-colour PNG is
over `--max-kb` it is written with a 256-colour palette instead (the renders are smooth, so that
costs little). The renders of `--renderer raycast` have the same names and work too.
"""

from __future__ import annotations

import argparse
import io
import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # files only
import matplotlib.image as mpimg  # noqa: E402
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from PIL import Image  # noqa: E402  (matplotlib's own dependency)

REPO_ROOT = Path(__file__).resolve().parent.parent
LABELS = ("no bounce light", "with LPV bake")
DPI = 100
LABEL_PX = 26  # height of the label strip above each image
GAP_PX = 6  # space between the two images


def load(path: Path) -> np.ndarray:
    if not path.is_file():
        raise SystemExit(f"readme_picture: {path} is missing (run: bash tools/main_job.sh --scene <scene>)")
    image = mpimg.imread(path)
    return image[..., :3]  # RGB; the renders may carry an alpha channel


def compose(before: np.ndarray, after: np.ndarray, width_px: int) -> bytes:
    """The two images side by side with their labels, as PNG bytes, width_px wide."""
    h, w = before.shape[:2]
    panel_w = (width_px - GAP_PX) / 2.0
    panel_h = panel_w * h / w
    height_px = int(round(panel_h + LABEL_PX))
    fig = plt.figure(figsize=(width_px / DPI, height_px / DPI), dpi=DPI, facecolor="white")
    for i, (image, label) in enumerate(zip((before, after), LABELS)):
        left = i * (panel_w + GAP_PX) / width_px
        ax = fig.add_axes((left, 0.0, panel_w / width_px, panel_h / height_px))
        ax.imshow(image, interpolation="lanczos")
        ax.set_axis_off()
        fig.text(left + panel_w / width_px / 2.0, 1.0 - (LABEL_PX / 2.0) / height_px, label,
                 ha="center", va="center", fontsize=11, color="#222222")
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=DPI, facecolor="white")
    plt.close(fig)
    return buffer.getvalue()


def smallest_png(png: bytes, max_bytes: int) -> bytes:
    """The PNG itself if it fits, else the same picture with a 256-colour palette."""
    if len(png) <= max_bytes:
        return png
    image = Image.open(io.BytesIO(png)).convert("RGB")
    palette = image.quantize(colors=256, method=Image.Quantize.MEDIANCUT, dither=Image.Dither.NONE)
    buffer = io.BytesIO()
    palette.save(buffer, format="PNG", optimize=True)
    return buffer.getvalue()


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--scene", default="cornell_open")
    parser.add_argument("--input-dir", type=Path, default=REPO_ROOT / "out")
    parser.add_argument("--output", type=Path, default=REPO_ROOT / "docs" / "images" / "before_after.png")
    parser.add_argument("--width", type=int, default=640, help="total width in pixels")
    parser.add_argument("--max-kb", type=int, default=150, help="above this the PNG gets a 256-colour palette")
    args = parser.parse_args(argv)
    before = load(args.input_dir / f"{args.scene}_before.png")
    after = load(args.input_dir / f"{args.scene}_after.png")
    if before.shape != after.shape:
        raise SystemExit(f"readme_picture: before {before.shape} and after {after.shape} differ in size")
    png = smallest_png(compose(before, after, args.width), args.max_kb * 1000)
    args.output.parent.mkdir(parents=True, exist_ok=True)
    args.output.write_bytes(png)
    size = Image.open(io.BytesIO(png)).size
    print(f"wrote {args.output} ({size[0]}x{size[1]} px, {len(png) / 1000:.1f} kB)")
    if len(png) > args.max_kb * 1000:
        print(f"readme_picture: still over {args.max_kb} kB", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
