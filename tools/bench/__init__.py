"""The benchmarks: `python -m tools.bench.engine` (the bake's stages), `python -m
tools.bench.kernels` (the GPU propagation kernels), `python -m tools.bench.blender` (the Blender
side; needs bpy). They print numbers and assert nothing."""
