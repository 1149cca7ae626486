"""How the write-back tells what it added from what the artist made: every datablock and node it
creates carries the custom property MARKER, and every node it inserts has a name starting with
NODE_PREFIX, so clear() and re-bakes find exactly what was added. New datablocks carry
PENDING_SUFFIX in their names until they replace the old ones (writeback.write_back)."""

from __future__ import annotations

MARKER = "lpv_writeback"
NODE_PREFIX = "LPV "
PENDING_SUFFIX = " (pending)"


def is_ours(item) -> bool:
    """Whether a datablock or node was made by the write-back (carries MARKER)."""
    return bool(item.get(MARKER, False))
