"""The accuracy tool: Cycles ground truth, error metrics, the sweep of bake settings, and the
published table and plot (`python -m tools.accuracy`). `reference` and `__main__` need bpy;
`metrics`, `sweep` and `report` do not."""
