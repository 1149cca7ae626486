"""A file transaction: every file of a write is written under a temporary name first (stage),
then they are renamed into place together (place), the old files they replace kept aside until
commit() deletes them; rollback() at any point puts the folder back as it was."""

from __future__ import annotations

import logging
import os
from typing import Callable, Optional

log = logging.getLogger(__name__)


class StagedFiles:
    """Files written under temporary names, renamed into place together, and put back as they
    were (old contents restored, new files removed) if the write-back fails later on."""

    def __init__(self) -> None:
        self._pending: list[tuple[str, str]] = []  # (temporary, final)
        self._placed: list[tuple[str, Optional[str]]] = []  # (final, backup of the old file or None)
        self._created_directories: list[str] = []  # deepest last
        self._moved: list[tuple[str, str]] = []  # (from, to)
        self._obsolete: list[str] = []  # deleted on commit

    def make_directory(self, directory: str) -> None:
        missing = []
        path = os.path.abspath(directory)
        while not os.path.isdir(path):
            missing.append(path)
            path = os.path.dirname(path)
        for path in reversed(missing):
            os.mkdir(path)
            self._created_directories.append(path)

    def stage(self, final_path: str, write: Callable[[str], object]) -> None:
        temporary = f"{final_path}.{os.getpid()}.tmp"
        self._pending.append((temporary, final_path))
        write(temporary)

    def move(self, source: str, destination: str) -> None:
        os.replace(source, destination)
        self._moved.append((source, destination))

    def delete_on_commit(self, path: str) -> None:
        self._obsolete.append(path)

    def place(self) -> None:
        for temporary, final_path in self._pending:
            backup = None
            if os.path.exists(final_path):
                backup = f"{final_path}.{os.getpid()}.old"
                os.replace(final_path, backup)
            self._placed.append((final_path, backup))
            os.replace(temporary, final_path)
        self._pending.clear()

    def commit(self) -> None:
        for _, backup in self._placed:
            if backup is not None and os.path.exists(backup):
                os.unlink(backup)
        for path in self._obsolete:
            if os.path.exists(path):
                os.unlink(path)
        self._placed.clear()
        self._moved.clear()
        self._obsolete.clear()

    def rollback(self) -> None:
        # Every step is tried even when one fails (a folder that refuses writes may refuse the
        # clean-up too): the error being rolled back is the one that gets raised.
        for temporary, _ in self._pending:
            _quietly(lambda: os.path.exists(temporary) and os.unlink(temporary))
        for final_path, backup in reversed(self._placed):
            if backup is not None:
                _quietly(lambda: os.replace(backup, final_path))
            else:
                _quietly(lambda: os.path.exists(final_path) and os.unlink(final_path))
        for source, destination in reversed(self._moved):
            _quietly(lambda: os.replace(destination, source))
        for path in reversed(self._created_directories):
            _quietly(lambda: os.listdir(path) or os.rmdir(path))
        self._pending.clear()
        self._placed.clear()
        self._moved.clear()
        self._obsolete.clear()
        self._created_directories.clear()


def _quietly(step: Callable[[], object]) -> None:
    try:
        step()
    except OSError as exc:
        log.warning("LPV: could not undo a file change: %s", exc)
