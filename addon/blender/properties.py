"""Scene settings (`scene.lpv`) and the per-object exclusion toggle (`object.lpv_exclude`).

Field names match the engine's Settings where they mean the same thing, so the scripting API's
overrides and the panel speak one vocabulary (to_engine_settings is the only translation).

New scenes start with the planner's settings (engine.settings.PLANNED): bounds around the lit
surfaces, shadow map size, occlusion and bounces decided from the scene, propagation stopped once
converged (iterations is then the cap). Every such decision has a switch here that fixes it:

    bounds_mode 'LIT' / 'SCENE'      Settings.bounds None, bounds_rule 'lit' / 'all'
    limit_to_camera (LIT)            Settings.focus_planes: the active camera's frustum
    use_cell_size, cell_size         Settings.cell_size (else None: resolution)
    rsm_size_auto, rsm_size          Settings.rsm_size 'auto' or the int
    occlusion 'AUTO' / 'ON' / 'OFF'  Settings.occlusion 'auto' / True / False
    converge, converge_fraction      Settings.converge_fraction (0 when converge is off)
    bounces_auto, bounces            Settings.bounces 'auto' or the int; bounce_threshold as is
    cascades_auto, cascades          Settings.cascades 'auto' or the int (with a cell size: nested
                                     levels of `resolution` cells when the bounds need more),
                                     centred on the active camera (Settings.cascade_centre)
    transport 'auto' / 'rays' / 'lpv' / 'ordinates'  Settings.transport (new scenes: PLANNED's, 'auto')
    ordinate_resolution              Settings.ordinate_resolution (made even)
    rays_auto, rays                  Settings.rays 'auto' or the int (transport 'rays')
    probe_budget                     Settings.probe_budget with transport 'rays' (0: None, the
                                     resolution decides the cells), else None"""

from __future__ import annotations

import bpy
from bpy.props import BoolProperty, EnumProperty, FloatProperty, FloatVectorProperty, IntProperty, PointerProperty, StringProperty

from ..engine import Settings
from ..engine.settings import AUTO, DEFAULT_ORDINATE_RESOLUTION, PLANNED, TRANSPORTS
from ..preview_schedule import PREVIEW_DEFAULTS

BACKEND_ITEMS = [
    ("auto", "Auto", "GPU compute where an OpenGL 4.3 context can be created, otherwise numpy"),
    ("gpu", "GPU", "moderngl compute shaders (OpenGL 4.3); fails where there is no such context"),
    ("cpu", "CPU", "numpy; slower, runs everywhere"),
]

# Explicit numbers: files saved before 'LIT' existed stored SCENE/OBJECT/MANUAL as 0/1/2.
BOUNDS_ITEMS = [
    ("LIT", "Lit Surfaces",
     "The surfaces that send or receive bounce light, decided from the scene (a large ground is cut to the part near what it lights)", 3),
    ("SCENE", "Scene", "The bounding box of every baked object, with one cell to spare", 0),
    ("OBJECT", "Object", "The bounding box of a chosen object (an empty or a cube that marks the volume)", 1),
    ("MANUAL", "Manual", "Explicit minimum and maximum corners in world space", 2),
]
# The bounds modes whose box the engine decides (Settings.bounds None), and the rule each uses.
AUTOMATIC_BOUNDS = {"LIT": "lit", "SCENE": "all"}

# Explicit numbers: files saved while occlusion was a checkbox stored it as 0/1 (off/on).
OCCLUSION_ITEMS = [
    ("AUTO", "Auto", "Build the geometry volume only where a surface can lie between a lit surface and one it lights", 2),
    ("ON", "On", "Let geometry block bounce light while it propagates (stops light leaking through walls)", 1),
    ("OFF", "Off", "No blocking: bounce light passes through geometry (faster)", 0),
]
OCCLUSION_TO_ENGINE = {"AUTO": AUTO, "ON": True, "OFF": False}

FRAME_MODE_ITEMS = [
    ("CURRENT", "Current Frame", "Bake the current frame only"),
    ("SCENE", "Scene Range", "Bake every frame of the scene's frame range"),
    ("CUSTOM", "Custom Range", "Bake the frames from Start to End"),
]

# Identifiers are the engine's Settings.transport names ('auto', then settings.TRANSPORTS in its
# order).
TRANSPORT_TEXT = {
    AUTO: ("Auto", "The planner picks: Rays wherever a ray tracer runs (Embree on the CPU, or the GPU), else LPV "
                   "Directions; the bake's report says which and why"),
    "rays": ("Rays", "Trace rays from probes (points all through the volume) to the real surfaces: bounce light that "
                     "follows the geometry and does not leak through walls"),
    "lpv": ("LPV", "The classic light propagation volume: the sunlit surfaces' light spreads from cell to cell (blurrier, "
                   "can leak through thin walls; kept to compare with)"),
    "ordinates": ("LPV Directions", "A light propagation volume that keeps the light's direction from cell to cell (fixed "
                                    "directions per cell instead of a blurred lobe; more memory, can leak through thin walls)"),
}
# Blender stores an enum by its number: the transports keep the numbers they had before Auto
# (their order in settings.TRANSPORTS), and Auto, listed first, takes the next, so files saved
# with a transport read it back unchanged.
TRANSPORT_NUMBERS = {name: k for k, name in enumerate(TRANSPORTS + (AUTO,))}
TRANSPORT_ITEMS = [(name, *TRANSPORT_TEXT.get(name, (name.title(), f"The engine's '{name}' transport")), TRANSPORT_NUMBERS[name])
                   for name in (AUTO,) + TRANSPORTS]
DEFAULT_TRANSPORT = PLANNED.get("transport", AUTO)  # the planner's pick unless the artist sets one
# The transports that take the Rays settings (probe budget, rays per probe): Auto bakes rays
# wherever a ray tracer runs (backends.transport_decision).
RAYS_TRANSPORTS = ("rays", AUTO)
DEFAULT_RAYS = PLANNED.get("rays", AUTO)
FIXED_RAYS = 256  # the Rays field's default, used when Auto Rays is switched off
DEFAULT_PROBE_BUDGET = PLANNED.get("probe_budget") or 0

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
        default=PLANNED["resolution"],
        min=1,
        soft_max=128,
        max=512,
    )
    use_cell_size: BoolProperty(
        name="Use Cell Size",
        description="Size the cells in metres instead of counting them: the volume gets as many cells as its bounds need "
                    "(coarsened when that would not fit the memory budget)",
        default=False,
    )
    cell_size: FloatProperty(
        name="Cell Size",
        description="Side of one cell of the light volume, with Use Cell Size",
        default=0.25,
        min=0.001,
        soft_min=0.01,
        soft_max=2.0,
        unit="LENGTH",
        subtype="DISTANCE",
    )
    iterations: IntProperty(
        name="Iterations",
        description="Propagation steps: light travels one cell per step (with Converge, the most steps)",
        default=PLANNED["iterations"],
        min=0,
        soft_max=128,
        max=10000,
    )
    converge: BoolProperty(
        name="Converge",
        description="Stop propagating once the light still to come is under Converge Fraction of the light baked "
                    "(and once light has crossed the occupied cells); Iterations is then the most steps",
        default=True,
    )
    converge_fraction: FloatProperty(
        name="Converge Fraction",
        description="With Converge: propagation stops once the flux still to come is below this fraction of the flux baked so far",
        default=PLANNED["converge_fraction"],
        min=0.0,
        max=0.5,
        soft_min=0.001,
        soft_max=0.1,
        precision=3,
        step=0.1,
        subtype="FACTOR",
    )
    rsm_size_auto: BoolProperty(
        name="Auto Shadow Map Size",
        description="Choose the shadow map size from the cell size (a few texels across each cell)",
        default=PLANNED["rsm_size"] == AUTO,
    )
    rsm_size: IntProperty(
        name="Shadow Map Size",
        description="Side of the reflective shadow map in texels; every lit texel becomes a virtual light",
        default=512,
        min=16,
        max=8192,
    )
    occlusion: EnumProperty(
        name="Occlusion",
        description="Whether geometry blocks bounce light while it propagates (stops light leaking through walls)",
        items=OCCLUSION_ITEMS,
        default="AUTO" if PLANNED["occlusion"] == AUTO else "ON",
    )
    bounces_auto: BoolProperty(
        name="Auto Bounces",
        description="Add bounces while the next one would still add at least Bounce Threshold of the light baked so far",
        default=PLANNED["bounces"] == AUTO,
    )
    bounces: IntProperty(
        name="Bounces",
        description="Light bounces to simulate without Auto Bounces (1: sun, surface, receiver)",
        default=1,
        min=1,
        max=8,
    )
    cascades_auto: BoolProperty(
        name="Auto Cascades",
        description="With Use Cell Size: nested grids, each twice the cell size, when the bounds need more cells than Resolution at the Cell Size",
        default=PLANNED["cascades"] == AUTO,
    )
    cascades: IntProperty(
        name="Cascades",
        description="Nested grids without Auto Cascades (1: one grid over the bounds); each level has Resolution cells and twice the "
        "cell size of the one inside it",
        default=1,
        min=1,
        max=16,
    )
    bounce_threshold: FloatProperty(
        name="Bounce Threshold",
        description="With Auto Bounces: a bounce is added only while its light is at least this fraction of the light baked so far",
        default=0.02,
        min=0.0,
        max=0.99,
        soft_max=0.2,
        precision=3,
        step=0.1,
        subtype="FACTOR",
    )
    transport: EnumProperty(
        name="Transport",
        description="How the bake carries the sun's light from the lit surfaces to the rest of the scene",
        items=TRANSPORT_ITEMS,
        default=DEFAULT_TRANSPORT,
    )
    rays_auto: BoolProperty(
        name="Auto Rays",
        description="With Rays: choose how many rays each probe (a point of the volume where light is gathered) traces",
        default=DEFAULT_RAYS == AUTO,
    )
    rays: IntProperty(
        name="Rays",
        description="With Rays, without Auto Rays: rays each probe (a point of the volume where light is gathered) traces "
                    "(more: less noise, slower)",
        default=FIXED_RAYS if DEFAULT_RAYS == AUTO else int(DEFAULT_RAYS),
        min=1,
        soft_min=16,
        soft_max=4096,
        max=65536,
    )
    probe_budget: IntProperty(
        name="Probe Budget",
        description="With Rays and without Use Cell Size: about how many probes the surfaces get (the cell size follows from "
                    "it; more: finer light, slower); 0 uses Resolution instead",
        default=DEFAULT_PROBE_BUDGET,
        min=0,
        soft_max=200000,
    )
    ordinate_resolution: IntProperty(
        name="Directions",
        description="With LPV Directions: directions per edge of each cube-map face (6 n^2 directions per cell; more: sharper "
                    "light, more memory and time)",
        default=DEFAULT_ORDINATE_RESOLUTION,
        min=2,
        max=16,
        step=2,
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
    bounds_mode: EnumProperty(name="Bounds", description="What the light volume covers", items=BOUNDS_ITEMS, default="LIT")
    limit_to_camera: BoolProperty(
        name="Limit to Camera",
        description="With Lit Surfaces: only surfaces inside the active camera's view (between its clip distances) count "
                    "as receivers of bounce light",
        default=False,
    )
    bounds_object: PointerProperty(
        name="Bounds Object", description="The object whose bounding box the volume covers", type=bpy.types.Object
    )
    bounds_min: FloatVectorProperty(name="Min", description="Volume corner with the smallest coordinates", subtype="XYZ", unit="LENGTH",
                                    default=(-5.0, -5.0, 0.0))
    bounds_max: FloatVectorProperty(name="Max", description="Volume corner with the largest coordinates", subtype="XYZ", unit="LENGTH",
                                    default=(5.0, 5.0, 5.0))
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
        name="Preview Resolution", description="Cells along the longest side for the quick auto-update bake",
        default=PREVIEW_DEFAULTS["preview_resolution"], min=1, max=512,
    )
    preview_iterations: IntProperty(
        name="Preview Iterations", description="Propagation steps of the quick auto-update bake",
        default=PREVIEW_DEFAULTS["preview_iterations"], min=0, max=10000,
    )
    preview_rsm_size: IntProperty(
        name="Preview Shadow Map Size", description="Shadow map side of the quick auto-update bake",
        default=PREVIEW_DEFAULTS["preview_rsm_size"], min=16, max=8192,
    )
    last_report: StringProperty(
        name="Last Bake", description="What the last bake did (JSON, shown in the panel)", default="", options={"HIDDEN"}
    )

    def to_engine_settings(self, bounds=None, depsgraph=None) -> Settings:
        """The engine's Settings for these properties. `bounds`: the explicit box (Object and
        Manual bounds, extract.volume_bounds); with Lit Surfaces or Scene bounds the engine decides
        the box. `depsgraph`: where the camera of Limit to Camera is read (evaluated), else the
        original objects are read. Raises SceneError when Limit to Camera has no camera."""
        automatic = self.bounds_mode in AUTOMATIC_BOUNDS
        focus_planes = None
        if automatic and bounds is None and self.bounds_mode == "LIT" and self.limit_to_camera:
            from .camera import camera_focus_planes  # bpy-dependent module: loaded on use

            focus_planes = camera_focus_planes(self.id_data, depsgraph)
        # Cascades are centred on the camera (the finest cells where the view starts); only where
        # cascades can happen, so that a camera move re-bakes nothing otherwise.
        cascade_centre = None
        camera = self.id_data.camera
        may_cascade = (self.use_cell_size and self.cascades_auto) or (not self.cascades_auto and self.cascades > 1)
        if may_cascade and camera is not None:
            evaluated = camera.evaluated_get(depsgraph) if depsgraph is not None else camera
            cascade_centre = tuple(float(v) for v in evaluated.matrix_world.translation)
        return Settings(
            resolution=self.resolution,
            cell_size=_decimal(self.cell_size) if self.use_cell_size else None,
            bounds=bounds,
            bounds_rule=AUTOMATIC_BOUNDS.get(self.bounds_mode, "all"),
            focus_planes=focus_planes,
            iterations=self.iterations,
            converge_fraction=_decimal(self.converge_fraction) if self.converge else 0.0,
            rsm_size=AUTO if self.rsm_size_auto else self.rsm_size,
            occlusion=OCCLUSION_TO_ENGINE[self.occlusion],
            bounces=AUTO if self.bounces_auto else self.bounces,
            bounce_threshold=_decimal(self.bounce_threshold),
            cascades=AUTO if self.cascades_auto else self.cascades,
            cascade_centre=cascade_centre,
            backend=self.backend,
            reemission=self.reemission,
            transport=self.transport,
            rays=AUTO if self.rays_auto else self.rays,
            probe_budget=self.probe_budget if self.transport in RAYS_TRANSPORTS and self.probe_budget > 0 else None,
            ordinate_resolution=self.ordinate_resolution + self.ordinate_resolution % 2,  # even (ordinates.py)
            memory_budget_bytes=int(self.memory_budget_gb * 1e9) if self.memory_budget_gb > 0.0 else None,
        )


def _decimal(value: float) -> float:
    """A float property as the artist typed it: Blender keeps single precision (0.01 reads back
    as 0.0099999998), the engine's settings and cache keys get the decimal."""
    return float(f"{value:.6g}")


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
