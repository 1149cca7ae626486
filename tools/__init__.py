"""Developer tools, never shipped in the extension zip: the accuracy tool (`python -m
tools.accuracy`), the benchmarks (`python -m tools.bench.engine`, `tools.bench.kernels`,
`tools.bench.blender`), the main job (`bash tools/main_job.sh`), the ray-cast preview renderer,
the sample .blend builder, the extension build and the set-up and test scripts. Run from the
repository root, where `addon` (the add-on package) is importable."""
