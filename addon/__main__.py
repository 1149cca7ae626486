"""Headless bakes of a frame range: `python -m addon bake FILE.blend --frames A-B [options]`.

    python -m addon bake shot.blend --frames 1-40 --output /farm/shot_lpv --resolution 48 --backend gpu

opens the .blend with the bpy module, registers the add-on, and bakes frames A..B (a sub-range of
the animation, so several machines can split one) exactly as Bake LPV does: one line per frame
("frame 12 (2/29): baked in 0.83 s", "frame 13 (3/29): reused frame 12"), the frames' EXR and VDB
files written into --output (default: the scene's Output Folder, //lpv/, i.e. next to the .blend).
Setting overrides are named as the engine's Settings fields (--resolution, --iterations,
--rsm-size, --backend, --reemission, --no-occlusion, --bounds) and apply to this bake only.

By default nothing is saved into the .blend: the run writes files only, and the .blend on disk is
unchanged. --save saves the file with the bake (images, node group, material inserts, LPV Volume
object, the frame keys that let later bakes reuse frames). With Scene bounds the grid is fitted to
the scene's whole frame range (plus the baked frames), so machines that bake different sub-ranges
of one shot compute the same grid (--grid-frames range fits it to the baked frames only).

Exit status 0 on success; anything that stops the bake (a bad path, a scene with no sun, a bad
frame range) exits 1 with one line on stderr (2 for a malformed command line).

Through a real Blender binary (its own Python; put this repository, or the installed extension,
on the path):

    blender --background shot.blend --python-expr "import sys; sys.path.insert(0, '/path/to/repo'); \\
        from addon.__main__ import main; sys.exit(main(['bake', '--frames', '1-40', '--output', '/farm/lpv']))"

With FILE left out, the file Blender already opened is baked (bpy.data.filepath); add
--python-exit-code 1 to get a non-zero exit status from Blender on failure. With the installed
extension, import `bl_ext.user_default.lpv_sun_bounce.__main__` instead of `addon.__main__`.
"""

from __future__ import annotations

import argparse
import os
import re
import sys
import time
from typing import Optional, Sequence


class CommandLineError(Exception):
    pass


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, not argparse's usage block
        raise CommandLineError(message)


def _parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="python -m addon", description="LPV Sun Bounce: headless bakes")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)
    bake = sub.add_parser("bake", help="bake a frame range of a .blend file")
    bake.add_argument("file", nargs="?", help=".blend file (default: the file Blender has open)")
    bake.add_argument("--frames", help="A-B or A (default: the scene's frame range)")
    bake.add_argument("--output", help="folder for the EXR/VDB files (default: the scene's Output Folder)")
    bake.add_argument("--scene", help="scene name (default: the file's active scene)")
    bake.add_argument("--save", action="store_true", help="save the .blend with the bake (default: save nothing)")
    bake.add_argument("--grid-frames", choices=("scene", "range"), default="scene",
                      help="Scene bounds: fit the grid to the scene's frame range (default) or the baked range")
    settings = bake.add_argument_group("settings (the engine's Settings fields; default: the scene's)")
    settings.add_argument("--resolution", type=int)
    settings.add_argument("--iterations", type=int)
    settings.add_argument("--rsm-size", dest="rsm_size", type=int)
    settings.add_argument("--backend", choices=("auto", "gpu", "cpu"))
    settings.add_argument("--reemission", choices=("beam", "cosine"))
    settings.add_argument("--transport", choices=("rays", "lpv"))
    settings.add_argument("--rays", type=int, help="rays per probe (transport rays)")
    settings.add_argument("--probe-budget", dest="probe_budget", type=int,
                          help="about this many probes on the surfaces sets the cell size (transport rays)")
    occlusion = settings.add_mutually_exclusive_group()
    occlusion.add_argument("--occlusion", dest="occlusion", action="store_true", default=None)
    occlusion.add_argument("--no-occlusion", dest="occlusion", action="store_false")
    settings.add_argument("--bounds", type=_bounds, metavar="XMIN,YMIN,ZMIN,XMAX,YMAX,ZMAX")
    return parser


def _bounds(text: str):
    values = [float(v) for v in text.split(",")]
    if len(values) != 6:
        raise argparse.ArgumentTypeError("--bounds needs six numbers")
    return tuple(values[:3]), tuple(values[3:])


def parse_frames(text: str) -> tuple[int, int]:
    match = re.fullmatch(r"\s*(\d+)\s*(?:-\s*(\d+)\s*)?", text or "")
    if not match:
        raise CommandLineError(f"--frames {text!r}: expected A-B or A (frame numbers >= 0)")
    start = int(match.group(1))
    end = int(match.group(2)) if match.group(2) is not None else start
    if end < start:
        raise CommandLineError(f"--frames {text}: the range ends before it starts ({end} < {start})")
    return start, end


def _one_line(exc: BaseException) -> str:
    text = " ".join(str(exc).split())
    if isinstance(exc, (CommandLineError, ValueError, FileNotFoundError)):
        return text
    return f"{type(exc).__name__}: {text}"


def bake_command(args, out=sys.stdout) -> int:
    if args.file is not None:
        path = os.path.abspath(args.file)
        if not os.path.isfile(path):
            raise FileNotFoundError(f"{args.file}: no such file")
        if not path.lower().endswith(".blend"):
            raise CommandLineError(f"{args.file}: not a .blend file")
    frames_arg = parse_frames(args.frames) if args.frames is not None else None

    import bpy

    if args.file is not None:
        bpy.ops.wm.open_mainfile(filepath=path)
    elif not bpy.data.filepath:
        raise CommandLineError("no .blend file given and none is open")
    if not hasattr(bpy.types.Scene, "lpv"):  # the installed extension may have registered it already
        from . import register

        register()
    from .blender import frames
    from .engine import Settings

    scene = bpy.data.scenes.get(args.scene) if args.scene else bpy.context.scene
    if scene is None:
        raise CommandLineError(f"no scene named {args.scene!r}")
    if args.scene and bpy.context.window is not None:
        bpy.context.window.scene = scene
    start, end = frames_arg if frames_arg is not None else (scene.frame_start, scene.frame_end)
    if end < start:
        raise CommandLineError(f"the scene's frame range ends before it starts ({end} < {start})")
    if args.output:
        scene.lpv.output_dir = os.path.join(os.path.abspath(args.output), "")
    overrides = {name: getattr(args, name) for name in ("resolution", "iterations", "rsm_size", "backend", "reemission", "occlusion", "bounds",
                                                         "transport", "rays", "probe_budget")
                 if getattr(args, name) is not None}
    Settings(**{k: v for k, v in overrides.items()})  # bad values fail here, before any work

    wanted = list(range(start, end + 1))
    whole_range = args.grid_frames == "scene" and scene.frame_end >= scene.frame_start
    grid_frames = list(range(scene.frame_start, scene.frame_end + 1)) if whole_range else None
    started = time.perf_counter()

    def on_frame(entry: dict) -> None:
        position = f"frame {entry['frame']} ({wanted.index(entry['frame']) + 1}/{len(wanted)})"
        if entry["action"] == "baked":
            print(f"{position}: baked in {entry['seconds']:.2f} s", file=out, flush=True)
        elif entry["action"] == "reused":
            print(f"{position}: reused frame {entry['from_frame']}", file=out, flush=True)
        else:
            print(f"{position}: up to date", file=out, flush=True)

    report = frames.bake_frames(scene, wanted, overrides=overrides or None, grid_frames=grid_frames, on_frame=on_frame)
    from .blender import writeback

    directory = writeback.output_directory(scene)
    print(f"{report['summary']} in {time.perf_counter() - started:.2f} s; files in {directory}", file=out, flush=True)
    for warning in report.get("warnings", []):
        print(f"warning: {warning}", file=out, flush=True)
    if args.save:
        bpy.ops.wm.save_mainfile()
        print(f"saved {bpy.data.filepath}", file=out, flush=True)
    else:
        print("the .blend was not saved (use --save to keep the bake in it)", file=out, flush=True)
    return 0


def main(argv: Optional[Sequence[str]] = None) -> int:
    try:
        args = _parser().parse_args(argv)
    except CommandLineError as exc:
        print(f"error: {_one_line(exc)}", file=sys.stderr, flush=True)
        return 2
    try:
        if args.command == "bake":
            return bake_command(args)
    except KeyboardInterrupt:
        print("error: interrupted", file=sys.stderr, flush=True)
        return 130
    except BaseException as exc:  # one line for the user; set LPV_DEBUG=1 for the traceback
        if os.environ.get("LPV_DEBUG"):
            import traceback

            traceback.print_exc()
        print(f"error: {_one_line(exc)}", file=sys.stderr, flush=True)
        return 1
    return 2


if __name__ == "__main__":
    sys.exit(main())
