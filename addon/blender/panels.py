"""Panels only draw: Properties > Render, the 3D viewport's "LPV" sidebar tab, and the object's
exclusion toggle in Properties > Object.

Each of the two LPV panels has the bake buttons and presets on top and the same sub-panels below:
Volume (bounds, cells), Simulation (the planner's decisions and their overrides), Output, Frames,
Auto Update and Last Bake (the report and the plan's decisions, one row each)."""

from __future__ import annotations

import json
import textwrap

import bpy

from ..engine.bake import RAYS_STAGES, STAGES
from .properties import RAYS_TRANSPORTS

PRESET_BUTTONS = (("auto", "Auto"), ("preview", "Preview"), ("balanced", "Balanced"), ("final", "Final"))


def _column(layout):
    col = layout.column()
    col.use_property_split = True
    col.use_property_decorate = False
    return col


def draw_lpv_settings(layout, context) -> None:
    """The whole panel in one layout (the sub-panels' contents in order)."""
    draw_bake_buttons(layout, context)
    for draw in (draw_volume, draw_simulation, draw_output):
        draw(layout, context)
    draw_frames(layout, context.scene.lpv)
    draw_auto_update(layout, context.scene)
    draw_last_report(layout, context.scene.lpv.last_report)


def draw_bake_buttons(layout, context) -> None:
    row = layout.row(align=True)
    row.scale_y = 1.4
    row.operator("lpv.bake", icon="LIGHT_SUN")
    row.operator("lpv.clear", icon="X", text="Clear")
    presets = layout.row(align=True)
    for preset, label in PRESET_BUTTONS:
        presets.operator("lpv.apply_preset", text=label).preset = preset


def draw_volume(layout, context) -> None:
    settings = context.scene.lpv
    col = _column(layout)
    col.prop(settings, "bounds_mode")
    if settings.bounds_mode == "OBJECT":
        col.prop(settings, "bounds_object")
    elif settings.bounds_mode == "MANUAL":
        col.prop(settings, "bounds_min")
        col.prop(settings, "bounds_max")
    elif settings.bounds_mode == "LIT":
        col.prop(settings, "limit_to_camera")
    col.prop(settings, "use_cell_size")
    if settings.use_cell_size:
        col.prop(settings, "cell_size")
        col.prop(settings, "cascades_auto")
        if not settings.cascades_auto:
            col.prop(settings, "cascades")
        col.prop(settings, "resolution", text="Cells per Level")
    else:
        rays = settings.transport in RAYS_TRANSPORTS
        if rays:
            col.prop(settings, "probe_budget")
        sub = col.column()
        sub.active = not rays or settings.probe_budget == 0
        sub.prop(settings, "resolution")
        if not settings.cascades_auto:
            col.prop(settings, "cascades")


def draw_simulation(layout, context) -> None:
    settings = context.scene.lpv
    col = _column(layout)
    col.prop(settings, "transport")
    rays = settings.transport in RAYS_TRANSPORTS
    if rays:
        row = col.row(heading="Rays")
        row.prop(settings, "rays_auto", text="Auto")
        sub = col.column()
        sub.active = not settings.rays_auto
        sub.prop(settings, "rays", text="Per Probe")
    else:
        row = col.row(heading="Shadow Map")
        row.prop(settings, "rsm_size_auto", text="Auto")
        sub = col.column()
        sub.active = not settings.rsm_size_auto
        sub.prop(settings, "rsm_size", text="Size")
        col.prop(settings, "occlusion")
    col.separator()
    col.prop(settings, "bounces_auto")
    sub = col.column()
    if settings.bounces_auto:
        sub.prop(settings, "bounce_threshold", text="Threshold")
    else:
        sub.prop(settings, "bounces")
    if rays:
        return
    col.separator()
    col.prop(settings, "converge")
    sub = col.column()
    sub.active = settings.converge
    sub.prop(settings, "converge_fraction", text="Fraction")
    col.prop(settings, "iterations", text="Most Iterations" if settings.converge else "Iterations")
    if settings.transport == "ordinates":
        col.prop(settings, "ordinate_resolution")
    else:
        col.prop(settings, "reemission")


def draw_output(layout, context) -> None:
    settings = context.scene.lpv
    col = _column(layout)
    col.prop(settings, "intensity")
    col.prop(settings, "output_dir")
    col.prop(settings, "backend")
    col.prop(settings, "memory_budget_gb")


def draw_frames(layout, settings) -> None:
    col = layout.column(heading="Frames")
    col.use_property_split = True
    col.use_property_decorate = False
    col.prop(settings, "frame_mode")
    if settings.frame_mode == "CUSTOM":
        sub = col.column(align=True)
        sub.prop(settings, "frame_start")
        sub.prop(settings, "frame_end")
    col.prop(settings, "bake_on_render")


def draw_auto_update(layout, scene) -> None:
    settings = scene.lpv
    col = layout.column()
    col.use_property_split = True
    col.use_property_decorate = False
    col.prop(settings, "auto_update")
    sub = col.column(align=True)
    sub.active = settings.auto_update
    sub.prop(settings, "preview_resolution", text="Preview Resolution")
    sub.prop(settings, "preview_iterations", text="Iterations")
    sub.prop(settings, "preview_rsm_size", text="Shadow Map Size")
    if settings.auto_update:
        from . import preview

        state = preview.state_of(scene)
        text = state.describe() if state is not None else "waiting for a change"
        col.label(text=f"Auto update: {text}", icon="ERROR" if state is not None and state.state == "error" else "TIME")


def draw_last_report(layout, report_json: str) -> None:
    lines = last_report_lines(report_json)
    if not lines:
        return
    box = layout.box()
    for text, icon in lines:
        box.label(text=text, icon=icon)
    rows = plan_rows(report_json)
    if not rows:
        return
    box = layout.box()
    box.label(text="Plan: what this bake simulated, and why", icon="PREFERENCES")
    for name, value, automatic, reason in rows:
        split = box.split(factor=0.4)
        split.label(text=name, icon="AUTO" if automatic else "DECORATE_LOCKED")
        split.label(text=f"{value}  ({'auto' if automatic else 'set'})")
        col = box.column(align=True)
        col.scale_y = 0.8
        for line in reason:
            col.label(text=line)


# Names the panel gives the plan's decisions (engine/planner.py, bake.py).
DECISION_LABELS = {
    "bounds": "Bounds",
    "resolution": "Cells",
    "rsm_size": "Shadow map",
    "occlusion": "Occlusion",
    "iterations": "Iterations",
    "iterations_run": "Iterations run",
    "bounces": "Bounces",
    "rays": "Rays per probe",
    "nothing to bake": "Nothing to bake",
}
REASON_WIDTH = 60  # characters per line of a decision's reason
REASON_LINES = 3  # the most lines a reason gets; a longer one ends in an ellipsis


def plan_rows(report_json: str) -> list[tuple[str, str, bool, list[str]]]:
    """The last bake's plan (stats["plan"]) as (name, value, automatic, reason lines) per decision;
    empty when the report has none."""
    try:
        report = json.loads(report_json) if report_json else {}
    except ValueError:
        return []
    rows = []
    for decision in report.get("plan", []) if isinstance(report, dict) else []:
        name = str(decision.get("decision", "?"))
        label = DECISION_LABELS.get(name, name.replace("_", " ").capitalize())
        rows.append((label, decision_value_text(name, decision.get("value")), bool(decision.get("automatic")),
                     wrap_reason(str(decision.get("reason", "")))))
    return rows


def decision_value_text(name: str, value) -> str:
    def number(v):
        return f"{v:.3g}" if isinstance(v, float) else str(v)

    if name == "bounds" and isinstance(value, list) and len(value) == 2:
        corner = ["(" + ", ".join(number(float(c)) for c in point) + ")" for point in value]
        return f"{corner[0]} to {corner[1]} m"
    if name == "resolution" and isinstance(value, list):
        return " x ".join(str(v) for v in value)
    if name == "occlusion" and isinstance(value, bool):
        return "built" if value else "skipped"
    if isinstance(value, bool):
        return "on" if value else "off"
    if isinstance(value, list):
        return ", ".join(number(v) for v in value)
    return number(value)


def wrap_reason(reason: str) -> list[str]:
    lines = textwrap.wrap(reason, REASON_WIDTH) or [""]
    if len(lines) > REASON_LINES:
        lines = lines[:REASON_LINES]
        lines[-1] = lines[-1][: REASON_WIDTH - 1].rstrip() + "\u2026"
    return lines


def last_report_lines(report_json: str) -> list[tuple[str, str]]:
    """The last-bake box as (text, icon) lines; empty when there is no report."""
    if not report_json:
        return []
    try:
        report = json.loads(report_json)
    except ValueError:
        return []
    if "error" in report:
        return [("Last auto-update bake failed", "ERROR"), (str(report["error"]), "NONE")]
    step = report.get("auto_update_step")
    lines = [("Last bake (auto-update step {})".format(step) if step else "Last bake", "INFO")]
    if report.get("summary") and len(report.get("frames_requested", [])) > 1:
        lines.append((f"Frames: {report['summary']}", "NONE"))
    dims = report.get("grid", {}).get("dims", [])
    lines.append((f"Backend: {report.get('backend', '?')} ({report.get('device', '')})", "NONE"))
    reason = str(report.get("backend_reason") or "")
    if "fell back" in reason:  # the user may expect the GPU: say why it did not run there
        lines.append((f"GPU not used: {reason}", "ERROR"))
    lines.append((f"Cells: {' x '.join(map(str, dims))} = {report.get('cells', 0):,}", "NONE"))
    lines.append((f"Objects: {report.get('objects', 0)}, triangles: {report.get('triangles', 0):,}", "NONE"))
    seconds = report.get("seconds", {})
    rays = report.get("transport") == "rays"
    stages = ", ".join(f"{name} {seconds[name]:.2f}" for name in (RAYS_STAGES if rays else STAGES) if name in seconds)
    lines.append((f"Seconds: {stages}; total {seconds.get('total', 0.0):.2f}", "NONE"))
    if rays:
        lines.append((f"Probes traced: {report.get('probes', 0):,}, {report.get('rays_per_probe', 0):,} rays each", "NONE"))
        lines.append((f"Rays: {report.get('rays', 0):,}, shadow rays {report.get('shadow_rays', 0):,}", "NONE"))
    else:
        flux = report.get("flux", {})

        def watts(key):
            values = flux.get(key, [0.0, 0.0, 0.0])
            return sum(values) / max(len(values), 1)

        lines.append((f"Flux injected {watts('injected'):.3g} W", "NONE"))
        lines.append((f"Occluded {watts('occluded'):.3g} W, left the volume {watts('left_grid'):.3g} W", "NONE"))
    reused = report.get("reused", [])
    if reused:
        lines.append((f"From the stage cache: {', '.join(reused)}", "FILE_CACHE"))
    cached = sorted({stage for entry in report.get("frames", []) for stage in entry.get("reused_stages", [])})
    if cached and len(report.get("frames", [])) > 1:
        frames = [entry["frame"] for entry in report["frames"] if entry.get("reused_stages")]
        lines.append((f"Frames with stages from the cache: {len(frames)} ({', '.join(cached)})", "FILE_CACHE"))
    for warning in report.get("warnings", []):
        lines.append((warning, "ERROR"))
    return lines


class LPV_PT_render(bpy.types.Panel):
    bl_label = "Light Propagation Volume"
    bl_idname = "LPV_PT_render"
    bl_space_type = "PROPERTIES"
    bl_region_type = "WINDOW"
    bl_context = "render"

    def draw(self, context):
        draw_bake_buttons(self.layout, context)


class LPV_PT_view3d(bpy.types.Panel):
    bl_label = "Light Propagation Volume"
    bl_idname = "LPV_PT_view3d"
    bl_space_type = "VIEW_3D"
    bl_region_type = "UI"
    bl_category = "LPV"

    def draw(self, context):
        draw_bake_buttons(self.layout, context)
        obj = context.active_object
        if obj is not None and obj.type == "MESH":
            self.layout.prop(obj, "lpv_exclude", text=f"Exclude '{obj.name}'")


def _draw_frames(layout, context):
    draw_frames(layout, context.scene.lpv)


def _draw_auto_update(layout, context):
    draw_auto_update(layout, context.scene)


def _draw_last_report(layout, context):
    draw_last_report(layout, context.scene.lpv.last_report)
    if not context.scene.lpv.last_report:
        layout.label(text="No bake yet")


# (id suffix, label, draw(layout, context), open by default)
SUB_PANELS = (
    ("volume", "Volume", draw_volume, True),
    ("simulation", "Simulation", draw_simulation, True),
    ("output", "Output", draw_output, False),
    ("frames", "Frames", _draw_frames, False),
    ("auto_update", "Auto Update", _draw_auto_update, False),
    ("last_bake", "Last Bake", _draw_last_report, True),
)


def _sub_panel(parent, suffix: str, label: str, draw_fn, is_open: bool):
    attributes = {
        "bl_label": label,
        "bl_idname": f"{parent.bl_idname}_{suffix}",
        "bl_parent_id": parent.bl_idname,
        "bl_space_type": parent.bl_space_type,
        "bl_region_type": parent.bl_region_type,
        "bl_options": set() if is_open else {"DEFAULT_CLOSED"},
        "draw": lambda self, context: draw_fn(self.layout, context),
    }
    for name in ("bl_context", "bl_category"):
        if hasattr(parent, name):
            attributes[name] = getattr(parent, name)
    return type(f"{parent.__name__}_{suffix}", (bpy.types.Panel,), attributes)


class LPV_PT_object(bpy.types.Panel):
    bl_label = "Light Propagation Volume"
    bl_idname = "LPV_PT_object"
    bl_space_type = "PROPERTIES"
    bl_region_type = "WINDOW"
    bl_context = "object"
    bl_options = {"DEFAULT_CLOSED"}

    @classmethod
    def poll(cls, context):
        return context.object is not None and context.object.type == "MESH"

    def draw(self, context):
        self.layout.prop(context.object, "lpv_exclude")


SUB_PANEL_CLASSES = tuple(_sub_panel(parent, *spec) for parent in (LPV_PT_render, LPV_PT_view3d) for spec in SUB_PANELS)
# Parents before their sub-panels: Blender registers a sub-panel only under a registered parent.
CLASSES = (LPV_PT_render, LPV_PT_view3d) + SUB_PANEL_CLASSES + (LPV_PT_object,)
