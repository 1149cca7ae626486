"""The files a bake writes, without Blender: the format layer between the engine and Blender.

    atlas        a level's probes and planes images: pages of z-slice atlases, packing, unpacking
    exr          the images as uncompressed RGBA float EXR files
    vdb          an uncompressed OpenVDB writer (the Volume object's display grids)
    frame_files  the names of a frame's files, its JSON levels sidecar, reading a level back
    staging      a file transaction: write under temporary names, place, commit or roll back

Everything here is numpy, OpenEXR and the standard library on top of addon.engine (Grid, SH
constants, LightVolume); nothing imports bpy, so all of it runs and is tested without Blender, and the engine
never imports it. addon.blender.writeback drives it and turns the files into datablocks.
"""
