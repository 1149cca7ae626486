"""The files a bake writes, without Blender: the format layer between the engine and Blender.

    atlas        the 2D atlas layout of a grid's z slices, packing and unpacking, radiance SH
    exr          the atlases as uncompressed RGBA float EXR files
    vdb          an uncompressed OpenVDB writer (the Volume object's display grids)
    frame_files  the names of a frame's files and its JSON levels sidecar
    staging      a file transaction: write under temporary names, place, commit or roll back

Everything here is numpy, OpenEXR and the standard library on top of addon.engine (Grid, SH
constants); nothing imports bpy, so all of it runs and is tested without Blender, and the engine
never imports it. addon.blender.writeback drives it and turns the files into datablocks.
"""
