"""One decision of the planner (planner.py): what it decided, the value, why, and whether it was
automatic (decided from the scene) or set (taken from the settings)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np


@dataclass
class Decision:
    name: str
    value: Any
    reason: str
    automatic: bool

    def to_json(self) -> dict:
        return {"decision": self.name, "value": _jsonable(self.value), "reason": self.reason, "automatic": self.automatic}

    @classmethod
    def from_json(cls, data: dict) -> "Decision":
        return cls(data["decision"], data["value"], data["reason"], bool(data["automatic"]))


def _jsonable(value):
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, (np.floating, np.integer, np.bool_)):
        return value.item()
    return value
