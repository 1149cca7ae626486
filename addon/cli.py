"""The command line: `python -m addon bake FILE.blend [--frames A-B] [options]`, and `plan`.

    python -m addon bake shot.blend --frames 1-40 --output /farm/shot_lpv --resolution 48 --backend gpu
    python -m addon bake shot.blend --frames 1-240 --workers 4              # a local cluster (farm.py)
    python -m addon bake shot.blend --frames 1-240 --scheduler tcp://host:8786
    python -m addon plan shot.blend --frames 1-240 --output /farm/shot_lpv  # then, per chunk:
    python -m addon bake shot.blend --frames 1-10 --plan /farm/shot_lpv/lpv_plan.json

`bake` opens the .blend with the bpy module, registers the add-on and bakes the frames exactly as
Bake LPV does: one line per frame, flushed as it happens ("frame 12 (2/29): baked in 0.83 s",
"frame 13 (3/29): reused frame 12", "frame 14 (4/29): up to date"), and a progress bar on a
terminal. Without --frames it bakes the current frame only, as the button's Current Frame does.
The frames' EXR, JSON and VDB files go into --output (default: the scene's Output Folder, //lpv/,
next to the .blend); the folder is checked for writing before any work. Nothing is saved into the
.blend unless --save: the run writes files only, and then a frame whose files carry its key (the
content hash of everything the bake reads) is skipped as up to date, so a re-run does only what is
missing or stale. Setting overrides are named as the engine's Settings fields and cover every
setting the panel has (--resolution, --cell-size, --transport, --rays, --reemission, ...).

Farms. With automatic bounds every frame's grid depends on the frames planned together, so a farm
plans once and ships the plan: --workers / --scheduler do that by themselves (farm.py); a farm
manager (Flamenco, Deadline) runs `plan` once, then `bake --plan` per chunk. Frame counts above
--max-frames (default MAX_FRAMES) stop before any work, as a typo's 0-1000000 would.

Exit status 0 on success; anything that stops the bake (a bad path, a scene with no sun, a bad
frame range, an output folder that refuses writes, a frame a farm could not bake) exits 1 with one
line on stderr; 2 for a malformed command line (`python -m addon` alone prints the usage).

Through a real Blender binary (its own Python; put this repository, or the installed extension,
on the path):

    blender --background shot.blend --python-expr "import sys; sys.path.insert(0, '/path/to/repo'); \\
        from addon.cli import main; sys.exit(main(['bake', '--frames', '1-40', '--output', '/farm/lpv']))"

With FILE left out, the file Blender already opened is baked (bpy.data.filepath); add
--python-exit-code 1 to get a non-zero exit status from Blender on failure. With the installed
extension, import `bl_ext.user_default.lpv_sun_bounce.cli` instead of `addon.cli`.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import sys
import tempfile
import time
from typing import Optional, Sequence

from .engine.settings import BACKENDS, REEMISSION_MODES, TRANSPORTS

MAX_FRAMES = 10_000  # 7 minutes at 24 fps: a longer range is almost always a typo; --max-frames goes past it
PLAN_FILE = "lpv_plan.json"
PLAN_FORMAT = 1
USAGE_EXAMPLE = """examples:
  python -m addon bake shot.blend                          bake the current frame into //lpv/
  python -m addon bake shot.blend --frames 1-240 --workers 2
  python -m addon bake shot.blend --frames 1-240 --scheduler tcp://host:8786
  python -m addon plan shot.blend --frames 1-240           plan once for a farm manager's chunks
run `python -m addon bake --help` for every option"""


class CommandLineError(Exception):
    pass


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, not argparse's usage block
        raise CommandLineError(message)


def _int_or_auto(text: str):
    if text == "auto":
        return "auto"
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number or 'auto', got {text!r}") from None


def _bounds(text: str):
    try:
        values = [float(v) for v in text.split(",")]
    except ValueError:
        values = []
    if len(values) != 6:
        raise argparse.ArgumentTypeError("--bounds needs six numbers: XMIN,YMIN,ZMIN,XMAX,YMAX,ZMAX")
    return tuple(values[:3]), tuple(values[3:])


OCCLUSION = {"on": True, "off": False, "auto": "auto"}
# The Settings fields the command line sets, by argparse destination (memory is given in GB).
SETTING_FIELDS = ("resolution", "cell_size", "bounds", "bounds_rule", "iterations", "converge_fraction", "rsm_size",
                  "occlusion", "bounces", "bounce_threshold", "cascades", "backend", "reemission", "transport", "rays",
                  "probe_budget", "ordinate_resolution", "memory_budget_gb")


def _frame_options(command: argparse.ArgumentParser) -> None:
    command.add_argument("file", nargs="?", help=".blend file (default: the file Blender has open)")
    command.add_argument("--frames", help="A-B or A (default: the current frame only)")
    command.add_argument("--output", help="folder for the EXR/JSON/VDB files (default: the scene's Output Folder)")
    command.add_argument("--scene", help="scene name (default: the file's active scene)")
    command.add_argument("--max-frames", dest="max_frames", type=int, default=MAX_FRAMES,
                         help=f"refuse ranges of more frames than this (default {MAX_FRAMES})")
    command.add_argument("--grid-frames", choices=("range", "scene"), default="range",
                         help="automatic bounds: fit the grid to the baked frames (default, as the button) or to "
                              "the scene's whole frame range")
    settings = command.add_argument_group("settings (the engine's Settings fields; default: the scene's)")
    settings.add_argument("--resolution", type=int, help="cells along the longest side")
    settings.add_argument("--cell-size", dest="cell_size", type=float, help="cell side in metres (replaces --resolution)")
    settings.add_argument("--bounds", type=_bounds, metavar="XMIN,YMIN,ZMIN,XMAX,YMAX,ZMAX", help="a fixed box")
    settings.add_argument("--bounds-rule", dest="bounds_rule", choices=("lit", "all"),
                          help="automatic bounds: the lit surfaces or every triangle")
    settings.add_argument("--iterations", type=int, help="propagation steps (transports lpv, ordinates)")
    settings.add_argument("--converge-fraction", dest="converge_fraction", type=float,
                          help="stop propagating when this fraction of the flux is still to come")
    settings.add_argument("--rsm-size", dest="rsm_size", type=_int_or_auto, metavar="N|auto")
    settings.add_argument("--occlusion", choices=tuple(OCCLUSION), help="the geometry volume blocks propagation")
    settings.add_argument("--no-occlusion", dest="occlusion", action="store_const", const="off", help="--occlusion off")
    settings.add_argument("--bounces", type=_int_or_auto, metavar="N|auto")
    settings.add_argument("--bounce-threshold", dest="bounce_threshold", type=float)
    settings.add_argument("--cascades", type=_int_or_auto, metavar="N|auto")
    settings.add_argument("--backend", choices=BACKENDS)
    settings.add_argument("--reemission", choices=REEMISSION_MODES)
    settings.add_argument("--transport", choices=("auto",) + TRANSPORTS,
                          help="auto: rays wherever a ray tracer runs, else ordinates")
    settings.add_argument("--rays", type=_int_or_auto, metavar="N|auto", help="rays per probe (transport rays)")
    settings.add_argument("--probe-budget", dest="probe_budget", type=int,
                          help="about this many probes on the surfaces sets the cell size (transport rays)")
    settings.add_argument("--ordinate-resolution", dest="ordinate_resolution", type=int, metavar="N",
                          help="directions per cube-face edge, even (transport ordinates: 6 N^2 directions)")
    settings.add_argument("--memory-budget-gb", dest="memory_budget_gb", type=float,
                          help="refuse bakes estimated to need more (default: the machine's free memory)")


def _parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="python -m addon", description="LPV Sun Bounce: headless bakes",
                     epilog=USAGE_EXAMPLE, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="command", parser_class=_Parser)
    bake = sub.add_parser("bake", help="bake frames of a .blend file", epilog=USAGE_EXAMPLE,
                          formatter_class=argparse.RawDescriptionHelpFormatter)
    _frame_options(bake)
    bake.add_argument("--save", action="store_true", help="save the .blend with the bake (default: save nothing)")
    bake.add_argument("--plan", help="bake with a plan written by `plan` (a farm's chunk): its settings and grid")
    farm = bake.add_argument_group("farm (Dask; farm.py)")
    where = farm.add_mutually_exclusive_group()
    where.add_argument("--workers", type=int, help="start a local cluster of N worker processes")
    where.add_argument("--scheduler", help="a running Dask scheduler, e.g. tcp://host:8786")
    farm.add_argument("--chunk", type=int, help="frames per task (default: about 4 tasks per worker, at most 10 frames)")
    plan = sub.add_parser("plan", help="plan the grid of a frame range once, for a farm's chunks")
    _frame_options(plan)
    plan.add_argument("--plan-file", dest="plan_file", help=f"where to write the plan (default: OUTPUT/{PLAN_FILE})")
    return parser


def parse_frames(text: str) -> tuple[int, int]:
    match = re.fullmatch(r"\s*(\d+)\s*(?:-\s*(\d+)\s*)?", text or "")
    if not match:
        raise CommandLineError(f"--frames {text!r}: expected A-B or A (frame numbers >= 0)")
    start = int(match.group(1))
    end = int(match.group(2)) if match.group(2) is not None else start
    if end < start:
        raise CommandLineError(f"--frames {text}: the range ends before it starts ({end} < {start})")
    return start, end


def check_frame_count(start: int, end: int, limit: int) -> None:
    count = end - start + 1
    if count > limit:
        raise CommandLineError(f"frames {start}-{end} are {count:,} frames, more than --max-frames {limit:,}; "
                               f"pass --max-frames {count} to bake them all")


def settings_overrides(args) -> dict:
    """The Settings fields the command line sets, checked by Settings itself (a bad value fails
    here, before any work)."""
    from .engine import Settings

    overrides = {name: getattr(args, name) for name in SETTING_FIELDS if getattr(args, name, None) is not None}
    if "occlusion" in overrides:
        overrides["occlusion"] = OCCLUSION[overrides["occlusion"]]
    if "memory_budget_gb" in overrides:
        overrides["memory_budget_bytes"] = int(overrides.pop("memory_budget_gb") * 1e9)
    Settings(**overrides)
    return overrides


def check_writable(directory: str) -> str:
    """The output folder, made if missing, with a test file written and removed: a folder that
    refuses writes stops the run before any work, in one line."""
    directory = os.path.abspath(directory)
    try:
        os.makedirs(directory, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=directory, prefix=".lpv_write_test_"):
            pass
    except OSError as exc:
        raise CommandLineError(f"cannot write to the output folder {directory}: {exc.strerror or exc}") from None
    return directory


# Errors whose message says it all (no type name in front): the bake's own.
PLAIN_ERRORS = ("SceneError", "NothingToBake", "OutputError", "FarmError", "BakeCancelled")


def _one_line(exc: BaseException) -> str:
    text = " ".join(str(exc).split())
    if isinstance(exc, (CommandLineError, ValueError, FileNotFoundError)) or type(exc).__name__ in PLAIN_ERRORS:
        return text
    return f"{type(exc).__name__}: {text}"


class FrameProgress:
    """One flushed line per frame; on a terminal also a bar that the engine's progress moves."""

    def __init__(self, out, total: int) -> None:
        self.out = out
        self.total = total
        self.tty = bool(getattr(out, "isatty", lambda: False)())
        self.started = time.perf_counter()
        self.last_line = 0.0
        self.done = 0

    def _clear(self) -> None:
        if self.tty:
            self.out.write("\r\033[K")

    def line(self, text: str) -> None:
        self._clear()
        print(text, file=self.out, flush=True)

    def frame(self, entry: dict, position: int) -> None:
        self.done += 1
        head = f"frame {entry['frame']} ({position}/{self.total})"
        if entry["action"] == "baked" and entry.get("reused_stages") == ["volume"]:
            self.line(f"{head}: reused from the stage cache (the same inputs were baked before) in {entry['seconds']:.2f} s")
        elif entry["action"] == "baked":
            self.line(f"{head}: baked in {entry['seconds']:.2f} s")
        elif entry["action"] == "reused":
            self.line(f"{head}: reused frame {entry['from_frame']} (its files linked)")
        elif entry["action"] == "empty":
            self.line(f"{head}: nothing to bake ({entry['reason']}): black")
        else:
            self.line(f"{head}: up to date")

    def progress(self, label: str, fraction: float) -> None:
        """The bake's progress callback (from the engine's thread too)."""
        now = time.perf_counter()
        if label.startswith("planning") and now - self.last_line > 5.0 and not self.tty:
            self.last_line = now
            self.line(label)
        if self.tty:
            width = 30
            filled = int(round(width * min(max(fraction, 0.0), 1.0)))
            eta = ""
            if fraction > 0.02:
                remaining = (now - self.started) * (1.0 - fraction) / fraction
                eta = f", about {remaining:.0f} s left"
            self.out.write(f"\r\033[K[{'#' * filled}{'.' * (width - filled)}] {fraction * 100:3.0f}% {label}{eta}")
            self.out.flush()

    def finish(self) -> None:
        self._clear()
        if self.tty:
            self.out.flush()


def _check_file(path: Optional[str]) -> Optional[str]:
    if path is None:
        return None
    path = os.path.abspath(path)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"{path}: no such file")
    if not path.lower().endswith(".blend"):
        raise CommandLineError(f"{path}: not a .blend file")
    return path


def open_scene(path: Optional[str], scene_name: Optional[str]):
    """Open the .blend (or take the one Blender has open), register the add-on, pick the scene."""
    import bpy

    if path is not None:
        try:
            bpy.ops.wm.open_mainfile(filepath=path)
        except RuntimeError as exc:
            raise CommandLineError(f"{path}: Blender cannot open it ({' '.join(str(exc).split())[:200]})") from None
    elif not bpy.data.filepath:
        raise CommandLineError("no .blend file given and none is open")
    from . import ensure_registered

    ensure_registered()
    scene = bpy.data.scenes.get(scene_name) if scene_name else bpy.context.scene
    if scene is None:
        raise CommandLineError(f"no scene named {scene_name!r}")
    if scene_name and bpy.context.window is not None:
        bpy.context.window.scene = scene
    return scene


def _early_checks(args) -> None:
    """What the command line alone can tell, before Blender opens anything."""
    if args.frames is not None:
        check_frame_count(*parse_frames(args.frames), args.max_frames)
    if args.output:
        check_writable(args.output)


def _frames_of(args, scene) -> list[int]:
    if args.frames is not None:
        start, end = parse_frames(args.frames)
    else:
        start = end = int(scene.frame_current)
    check_frame_count(start, end, args.max_frames)
    return list(range(start, end + 1))


def _grid_frames(args, scene) -> Optional[list[int]]:
    if args.grid_frames == "scene" and scene.frame_end >= scene.frame_start:
        check_frame_count(scene.frame_start, scene.frame_end, args.max_frames)
        return list(range(scene.frame_start, scene.frame_end + 1))
    return None


def _output_folder(args, scene) -> str:
    from .blender import writeback

    if args.output:
        scene.lpv.output_dir = os.path.join(os.path.abspath(args.output), "")
    return check_writable(writeback.output_directory(scene))


def read_plan(path: str) -> dict:
    try:
        with open(path, encoding="utf-8") as f:
            record = json.load(f)
    except (OSError, ValueError) as exc:
        raise CommandLineError(f"--plan {path}: cannot read it ({exc})") from None
    if record.get("format") != PLAN_FORMAT:
        raise CommandLineError(f"--plan {path}: not a plan of format {PLAN_FORMAT}")
    overrides = dict(record["overrides"])
    if overrides.get("bounds") is not None:
        overrides["bounds"] = tuple(tuple(corner) for corner in overrides["bounds"])
    record["overrides"] = overrides
    return record


def write_plan(path: str, scene, frames: list[int], overrides: dict, sequence_plan) -> None:
    record = {"format": PLAN_FORMAT, "scene": scene.name, "frames": [frames[0], frames[-1]], "overrides": overrides,
              "sequence": sequence_plan.to_json() if sequence_plan is not None else None}
    temporary = f"{path}.{os.getpid()}.tmp"
    with open(temporary, "w", encoding="utf-8") as f:
        json.dump(record, f, indent=1)
    os.replace(temporary, path)


def plan_and_write(args, scene, wanted: list[int], overrides: dict, plan_path: str, out):
    """Plan the sequence's grid for `wanted` (with progress) and write the plan file; returns the
    SequencePlan, or None with explicit bounds."""
    from .blender import frames

    shown = FrameProgress(out, len(wanted))
    plan = frames.plan_frames(scene, wanted, overrides or None, _grid_frames(args, scene), shown.progress)
    shown.finish()
    write_plan(plan_path, scene, wanted, overrides, plan)
    return plan


def plan_command(args, out=sys.stdout) -> int:
    path = _check_file(args.file)
    overrides = settings_overrides(args)
    _early_checks(args)
    scene = open_scene(path, args.scene)
    wanted = _frames_of(args, scene)
    directory = _output_folder(args, scene)
    started = time.perf_counter()
    plan_path = os.path.abspath(args.plan_file) if args.plan_file else os.path.join(directory, PLAN_FILE)
    plan = plan_and_write(args, scene, wanted, overrides, plan_path, out)
    what = (f"one grid of {'x'.join(map(str, plan.grid.dims))} cells" + (f" in {len(plan.levels)} levels" if plan.cascaded else "")
            if plan is not None else "explicit bounds: every machine plans the same grid itself")
    print(f"planned frames {wanted[0]}-{wanted[-1]} in {time.perf_counter() - started:.2f} s: {what}; plan in {plan_path}",
          file=out, flush=True)
    return 0


def bake_command(args, out=sys.stdout) -> int:
    path = _check_file(args.file)
    plan_record = read_plan(args.plan) if args.plan else None
    overrides = settings_overrides(args)
    if plan_record is not None:
        if overrides:
            raise CommandLineError("--plan: the settings come from the plan (give them to `plan`)")
        overrides = plan_record["overrides"]
    _early_checks(args)
    if (args.workers is not None or args.scheduler) and args.plan:
        raise CommandLineError("--plan is for one chunk of a farm; --workers/--scheduler plan by themselves")
    if args.workers is not None and args.workers < 1:
        raise CommandLineError(f"--workers {args.workers}: at least 1")
    scene = open_scene(path, args.scene)
    wanted = _frames_of(args, scene)
    directory = _output_folder(args, scene)
    from .blender import frames, writeback
    from .engine import sequence

    started = time.perf_counter()
    sequence_plan = sequence.SequencePlan.from_json(plan_record["sequence"]) if plan_record and plan_record["sequence"] else None
    if args.workers is not None or args.scheduler:
        from . import farm

        plan_path = os.path.join(directory, PLAN_FILE)
        sequence_plan = plan_and_write(args, scene, wanted, overrides, plan_path, out)
        result = farm.bake_on_cluster(path or bpy_filepath(), scene.name, wanted, directory, plan_path,
                                      workers=args.workers, scheduler=args.scheduler, chunk=args.chunk, out=out)
        if not result.ok:
            raise farm.FarmError(result.summary)
        if not args.save:
            print("the .blend was not saved (use --save to keep the bake in it)", file=out, flush=True)
            return 0
        print("putting the farm's frames into the .blend (the stage cache holds every frame)", file=out, flush=True)

    shown = FrameProgress(out, len(wanted))
    positions = {frame: i + 1 for i, frame in enumerate(wanted)}
    report = frames.bake_frames(scene, wanted, overrides=overrides or None, progress=shown.progress,
                                grid_frames=_grid_frames(args, scene), on_frame=lambda e: shown.frame(e, positions[e["frame"]]),
                                plan=sequence_plan, files_only=not args.save)
    shown.finish()
    print(f"{report['summary']} in {time.perf_counter() - started:.2f} s; files in {writeback.output_directory(scene)}",
          file=out, flush=True)
    for warning in report.get("warnings", []):
        print(f"warning: {warning}", file=out, flush=True)
    if args.save:
        import bpy

        bpy.ops.wm.save_mainfile()
        print(f"saved {bpy.data.filepath}", file=out, flush=True)
    else:
        print("the .blend was not saved (use --save to keep the bake in it)", file=out, flush=True)
    return 0


def bpy_filepath() -> str:
    import bpy

    return bpy.data.filepath


def main(argv: Optional[Sequence[str]] = None) -> int:
    if hasattr(sys.stdout, "reconfigure"):
        sys.stdout.reconfigure(line_buffering=True)  # every line reaches a pipe or a log as it is printed
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = _parser()
    if not argv:
        print(parser.format_usage().rstrip() + "\n\n" + USAGE_EXAMPLE, file=sys.stderr, flush=True)
        return 2
    try:
        args = parser.parse_args(argv)
        if args.command is None:
            raise CommandLineError("a command is needed: bake or plan")
    except CommandLineError as exc:
        print(f"error: {_one_line(exc)} (python -m addon --help)", file=sys.stderr, flush=True)
        return 2
    try:
        return {"bake": bake_command, "plan": plan_command}[args.command](args)
    except KeyboardInterrupt:
        print("error: interrupted", file=sys.stderr, flush=True)
        return 130
    except BaseException as exc:  # one line for the user; set LPV_DEBUG=1 for the traceback
        if os.environ.get("LPV_DEBUG"):
            import traceback

            traceback.print_exc()
        print(f"error: {_one_line(exc)}", file=sys.stderr, flush=True)
        return 1
