"""Stage results on disk, keyed by a content hash of what each stage reads, so that a bake whose
inputs did not change reuses them, across frames and across sessions (the add-on keeps the cache
beside its output files).

    light      the shadow maps and their injection: triangles, albedo, suns, grid, shadow map size
    geometry   the face transmittances: triangles and grid (the sun does not matter: a moving sun
               reuses them every frame)
    surfaces   transport 'rays': the probe mask and the dual cells' planes (visibility.py): triangles
               and grid (a moving sun reuses them)
    volume     the finished light volume: every input and every setting that changes the result

Keys hash the engine's own code too (code_fingerprint): a new version of the add-on never reads an
old result. Entries are .npz files written to a temporary name and renamed, so a bake killed
mid-write leaves no half file; an unreadable entry counts as missing. The folder is kept under
`max_bytes` by deleting the least recently used entries after each store."""

from __future__ import annotations

import dataclasses
import hashlib
import io
import json
import logging
import os
from pathlib import Path
from typing import Optional

import numpy as np

from .volume import write_atomically

log = logging.getLogger(__name__)

CACHED_STAGES = ("light", "occlusion", "surfaces", "volume")
DEFAULT_MAX_BYTES = 2 * 1024**3

_fingerprint: Optional[str] = None


def code_fingerprint() -> str:
    """sha256 of the engine's Python files and the GPU shaders (every file: the benchmarks live in
    tools/, outside the engine, so editing one does not invalidate the stage caches)."""
    global _fingerprint
    if _fingerprint is None:
        digest = hashlib.sha256()
        engine = Path(__file__).resolve().parent
        sources = sorted(engine.glob("*.py"))
        for shaders in (engine.parent / "shaders", engine.parent.parent / "shaders"):
            if shaders.is_dir():
                sources += sorted(p for p in shaders.iterdir() if p.is_file())
        for path in sources:
            digest.update(path.name.encode())
            digest.update(path.read_bytes())
        _fingerprint = digest.hexdigest()
    return _fingerprint


def content_key(stage: str, *parts) -> str:
    """sha256 over the stage's name, the code fingerprint and the parts: numpy arrays by dtype,
    shape and bytes, anything else as JSON."""
    digest = hashlib.sha256(f"lpv-stage {stage} {code_fingerprint()}\n".encode())
    for part in parts:
        if isinstance(part, np.ndarray):
            array = np.ascontiguousarray(part)
            digest.update(f"array {array.dtype.str} {array.shape}\n".encode())
            digest.update(array.tobytes())
        else:
            if dataclasses.is_dataclass(part):
                part = dataclasses.asdict(part)
            digest.update(json.dumps(part, sort_keys=True, default=list).encode())
        digest.update(b"\n")
    return digest.hexdigest()


class StageCache:
    """A folder of stage results. load() returns a dict of arrays or None; store() writes one."""

    def __init__(self, directory, max_bytes: int = DEFAULT_MAX_BYTES) -> None:
        self.directory = Path(directory)
        self.max_bytes = int(max_bytes)
        self.hits: list[str] = []  # "stage" for each reuse, in order (the bake's stats list them)

    def _path(self, stage: str, key: str) -> Path:
        if stage not in CACHED_STAGES:
            raise ValueError(f"unknown cache stage {stage!r}")
        return self.directory / f"{stage}-{key}.npz"

    def load(self, stage: str, key: str) -> Optional[dict]:
        path = self._path(stage, key)
        if not path.is_file():
            return None
        try:
            with np.load(path, allow_pickle=False) as data:
                arrays = {name: data[name].copy() for name in data.files}
            os.utime(path)  # least recently *used* is what eviction removes
        except Exception as exc:  # a damaged entry is a miss, not a failed bake
            log.warning("LPV cache: could not read %s (%s); recomputing", path.name, exc)
            return None
        self.hits.append(stage)
        return arrays

    def store(self, stage: str, key: str, arrays: dict) -> None:
        """Write an entry; a failure to write (disk full, read-only folder) is logged, not raised:
        the bake's result does not depend on it."""
        path = self._path(stage, key)
        try:
            self.directory.mkdir(parents=True, exist_ok=True)
            buffer = io.BytesIO()
            np.savez(buffer, **arrays)
            write_atomically(path, buffer.getvalue())
            self._evict()
        except OSError as exc:
            log.warning("LPV cache: could not write %s (%s)", path.name, exc)

    def _evict(self) -> None:
        entries = []
        for path in self.directory.glob("*.npz"):
            try:
                stat = path.stat()
            except OSError:
                continue
            entries.append((stat.st_mtime, stat.st_size, path))
        total = sum(size for _, size, _ in entries)
        for _, size, path in sorted(entries):
            if total <= self.max_bytes:
                break
            try:
                path.unlink()
                total -= size
            except OSError:
                pass
