"""Panels only draw: Properties > Render, the 3D viewport's "LPV" sidebar tab, and the object's
exclusion toggle in Properties > Object."""

from __future__ import annotations

import json

import bpy


def draw_lpv_settings(layout, context) -> None:
    settings = context.scene.lpv
    row = layout.row(align=True)
    row.scale_y = 1.4
    row.operator("lpv.bake", icon="LIGHT_SUN")
    row.operator("lpv.clear", icon="X", text="Clear")

    presets = layout.row(align=True)
    for preset, label in (("preview", "Preview"), ("balanced", "Balanced"), ("final", "Final")):
        presets.operator("lpv.apply_preset", text=label).preset = preset
    col = layout.column()
    col.use_property_split = True
    col.use_property_decorate = False
    col.prop(settings, "resolution")
    col.prop(settings, "iterations")
    col.prop(settings, "rsm_size")
    col.prop(settings, "occlusion")
    col.prop(settings, "intensity")
    col.prop(settings, "backend")
    col.prop(settings, "reemission")
    col.prop(settings, "memory_budget_gb")
    col.prop(settings, "bounds_mode")
    if settings.bounds_mode == "OBJECT":
        col.prop(settings, "bounds_object")
    elif settings.bounds_mode == "MANUAL":
        col.prop(settings, "bounds_min")
        col.prop(settings, "bounds_max")
    col.prop(settings, "output_dir")
    draw_frames(layout, settings)
    draw_auto_update(layout, context.scene)
    draw_last_report(layout, settings.last_report)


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
    dims = report.get("grid", {}).get("dims", [])
    lines.append((f"Backend: {report.get('backend', '?')} ({report.get('device', '')})", "NONE"))
    reason = str(report.get("backend_reason") or "")
    if "fell back" in reason:  # the user may expect the GPU: say why it did not run there
        lines.append((f"GPU not used: {reason}", "ERROR"))
    lines.append((f"Cells: {' x '.join(map(str, dims))} = {report.get('cells', 0):,}", "NONE"))
    lines.append((f"Objects: {report.get('objects', 0)}, triangles: {report.get('triangles', 0):,}", "NONE"))
    seconds = report.get("seconds", {})
    stages = ", ".join(f"{name} {seconds[name]:.2f}" for name in ("rsm", "inject", "geometry", "propagate") if name in seconds)
    lines.append((f"Seconds: {stages}; total {seconds.get('total', 0.0):.2f}", "NONE"))
    flux = report.get("flux", {})

    def watts(key):
        values = flux.get(key, [0.0, 0.0, 0.0])
        return sum(values) / max(len(values), 1)

    lines.append((f"Flux injected {watts('injected'):.3g} W", "NONE"))
    lines.append((f"Occluded {watts('occluded'):.3g} W, left the volume {watts('left_grid'):.3g} W", "NONE"))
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
        draw_lpv_settings(self.layout, context)


class LPV_PT_view3d(bpy.types.Panel):
    bl_label = "Light Propagation Volume"
    bl_idname = "LPV_PT_view3d"
    bl_space_type = "VIEW_3D"
    bl_region_type = "UI"
    bl_category = "LPV"

    def draw(self, context):
        draw_lpv_settings(self.layout, context)
        obj = context.active_object
        if obj is not None and obj.type == "MESH":
            self.layout.prop(obj, "lpv_exclude", text=f"Exclude '{obj.name}'")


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


CLASSES = (LPV_PT_render, LPV_PT_view3d, LPV_PT_object)
