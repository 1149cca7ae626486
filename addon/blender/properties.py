"""Scene settings (`scene.lpv`) and the per-object exclusion toggle (`object.lpv_exclude`).

Field names match the engine's Settings where they mean the same thing, so the scripting API's
overrides and the panel speak one vocabulary (to_engine_settings is the only translation)."""

from __future__ import annotations

import bpy
from bpy.props import BoolProperty, EnumProperty, FloatProperty, FloatVectorProperty, IntProperty, PointerProperty, StringProperty

from ..engine import Settings

BACKEND_ITEMS = [
    ("auto", "Auto", "GPU compute where an OpenGL 4.3 context can be created, otherwise numpy"),
    ("gpu", "GPU", "moderngl compute shaders (OpenGL 4.3); fails where there is no such context"),
    ("cpu", "CPU", "numpy; slower, runs everywhere"),
]

BOUNDS_ITEMS = [
    ("SCENE", "Scene", "The bounding box of every baked object, with one cell to spare"),
    ("OBJECT", "Object", "The bounding box of a chosen object (an empty or a cube that marks the volume)"),
    ("MANUAL", "Manual", "Explicit minimum and maximum corners in world space"),
]

FRAME_MODE_ITEMS = [
    ("CURRENT", "Current Frame", "Bake the current frame only"),
    ("SCENE", "Scene Range", "Bake every frame of the scene's frame range"),
    ("CUSTOM", "Custom Range", "Bake the frames from Start to End"),
]

REEMISSION_ITEMS = [
    ("directional", "Directional",
     "Light that crossed a cell face travels on with the directions it had inside that face's cone (least diffusive)"),
    ("beam", "Beam", "Light that crossed a cell face is spread evenly over that face's cone"),
    ("cosine", "Cosine", "Kaplanyan's cosine lobe along the face normal (the classic scheme)"),
]


class LPV_SceneSettings(bpy.types.PropertyGroup):
    resolution: IntProperty(
        name="Resolution",
        description="Cells along the longest side of the volume (cells are cubes)",
        default=32,
        min=1,
        soft_max=128,
        max=512,
    )
    iterations: IntProperty(
        name="Iterations",
        description="Propagation steps: light travels one cell per step",
        default=32,
        min=0,
        soft_max=128,
        max=10000,
    )
    rsm_size: IntProperty(
        name="Shadow Map Size",
        description="Side of the reflective shadow map in texels; every lit texel becomes a virtual light",
        default=512,
        min=16,
        max=8192,
    )
    occlusion: BoolProperty(
        name="Occlusion",
        description="Let geometry block bounce light while it propagates (stops light leaking through walls)",
        default=True,
    )
    intensity: FloatProperty(
        name="Intensity",
        description="Multiplier on the baked indirect light (1 is physically correct)",
        default=1.0,
        min=0.0,
        soft_max=4.0,
    )
    backend: EnumProperty(name="Backend", description="Where the bake runs", items=BACKEND_ITEMS, default="auto")
    reemission: EnumProperty(
        name="Re-emission", description="How propagated light leaves a cell", items=REEMISSION_ITEMS, default="directional"
    )
    bounds_mode: EnumProperty(name="Bounds", description="What the light volume covers", items=BOUNDS_ITEMS, default="SCENE")
    bounds_object: PointerProperty(
        name="Bounds Object", description="The object whose bounding box the volume covers", type=bpy.types.Object
    )
    bounds_min: FloatVectorProperty(name="Min", description="Volume corner with the smallest coordinates", subtype="XYZ", unit="LENGTH", default=(-5.0, -5.0, 0.0))
    bounds_max: FloatVectorProperty(name="Max", description="Volume corner with the largest coordinates", subtype="XYZ", unit="LENGTH", default=(5.0, 5.0, 5.0))
    output_dir: StringProperty(
        name="Output Folder",
        description="Where the baked EXR and VDB files go (// is the folder of the .blend file)",
        default="//lpv/",
        subtype="DIR_PATH",
    )
    memory_budget_gb: FloatProperty(
        name="Memory Budget (GB)",
        description="Refuse bakes whose estimated memory exceeds this; 0 uses the memory the machine has free",
        default=0.0,
        min=0.0,
        soft_max=64.0,
    )
    frame_mode: EnumProperty(
        name="Frames",
        description="Which frames Bake LPV bakes",
        items=FRAME_MODE_ITEMS,
        default="CURRENT",
    )
    frame_start: IntProperty(name="Start", description="First frame of a custom range", default=1, min=0)
    frame_end: IntProperty(name="End", description="Last frame of a custom range", default=250, min=0)
    bake_on_render: BoolProperty(
        name="Bake on Render",
        description="Before each rendered frame (F12, Ctrl F12, command line), bake it if its bake is missing or stale",
        default=False,
    )
    auto_update: BoolProperty(
        name="Auto Update",
        description="Re-bake at the preview settings when the sun or an object changes, then refine in idle moments",
        default=False,
    )
    preview_resolution: IntProperty(
        name="Preview Resolution", description="Cells along the longest side for the quick auto-update bake", default=16, min=1, max=512
    )
    preview_iterations: IntProperty(
        name="Preview Iterations", description="Propagation steps of the quick auto-update bake", default=8, min=0, max=10000
    )
    preview_rsm_size: IntProperty(
        name="Preview Shadow Map Size", description="Shadow map side of the quick auto-update bake", default=256, min=16, max=8192
    )
    last_report: StringProperty(
        name="Last Bake", description="What the last bake did (JSON, shown in the panel)", default="", options={"HIDDEN"}
    )

    def to_engine_settings(self, bounds=None) -> Settings:
        return Settings(
            resolution=self.resolution,
            bounds=bounds,
            iterations=self.iterations,
            rsm_size=self.rsm_size,
            occlusion=self.occlusion,
            backend=self.backend,
            reemission=self.reemission,
            memory_budget_bytes=int(self.memory_budget_gb * 1e9) if self.memory_budget_gb > 0.0 else None,
        )


CLASSES = (LPV_SceneSettings,)


def register() -> None:
    for cls in CLASSES:
        bpy.utils.register_class(cls)
    bpy.types.Scene.lpv = PointerProperty(type=LPV_SceneSettings)
    bpy.types.Object.lpv_exclude = BoolProperty(
        name="Exclude from LPV",
        description="Leave this object out of the bake: it neither reflects nor blocks bounce light",
        default=False,
    )


def unregister() -> None:
    del bpy.types.Object.lpv_exclude
    del bpy.types.Scene.lpv
    for cls in reversed(CLASSES):
        bpy.utils.unregister_class(cls)
