"""Which folders are m3vsnet's outputs (marker files) and which run writes one now (locks).

An output folder this project made carries a marker: a run folder (one scene's depth maps, what
``infer`` and each scene of ``reconstruct`` write) a ``settings.json`` with ``"kind": "m3vsnet run"``,
a batch folder (``reconstruct``'s folder above its scenes) a ``batch.json`` with ``"kind": "m3vsnet
batch"``, a pseudo-label folder (``m3vsnet pseudo-label``) a ``pseudo_labels.json`` with ``"kind":
"m3vsnet pseudo-labels"``.  The output guard (:func:`m3vsnet.runtime.runs.guard.check_output_folder`) reads them.

:class:`RunLock` holds an exclusive lock on a folder while a run writes it (``fcntl.flock`` on a lock file
with the holder's pid): a second run into a locked folder stops with one line naming the holder; the lock
of a process that died (``kill -9``) is released by the kernel and taken over by the next run.
"""

from __future__ import annotations

import json
import os
import socket
from pathlib import Path

from m3vsnet.runtime.errors import InputError

#: ``settings.json``'s marker of a run folder (depth maps of one scene).
RUN_KIND = "m3vsnet run"
#: ``batch.json``'s marker of a batch folder (the run folders of several scenes).
BATCH_KIND = "m3vsnet batch"
#: ``pseudo_labels.json``'s marker of a pseudo-label folder (sparse depth labels of several scenes).
LABELS_KIND = "m3vsnet pseudo-labels"
#: The marker file of each kind.
MARKER_FILES = {RUN_KIND: "settings.json", BATCH_KIND: "batch.json", LABELS_KIND: "pseudo_labels.json"}
#: What each kind is, for messages.
KIND_DESCRIPTIONS = {RUN_KIND: "a run folder (one scene's depth maps)", BATCH_KIND: "a batch folder (several scenes)",
                     LABELS_KIND: "a pseudo-label folder"}
#: The key a marker written before the ``kind`` field existed is recognised by.
_LEGACY_KEYS = {RUN_KIND: "inference", LABELS_KIND: "settings"}
#: The lock file a running command keeps in the folder it writes (removed when it ends).
LOCK_FILE = ".m3vsnet.lock"


def folder_kind(path: Path) -> str | None:
    """The kind of m3vsnet output folder ``path`` is (:data:`RUN_KIND`, :data:`BATCH_KIND`) or None.

    Folders written before the markers existed are recognised by what they hold: a run folder by a
    ``settings.json`` with an ``inference`` record, a pseudo-label folder by a ``pseudo_labels.json`` with
    its ``settings``, a batch folder by holding nothing but run folders
    (and its ``index.html``).
    """
    for kind, name in MARKER_FILES.items():
        try:
            record = json.loads((path / name).read_text(encoding="utf-8"))
        except (OSError, ValueError):
            continue
        if isinstance(record, dict) and (record.get("kind") == kind
                                         or ("kind" not in record and _LEGACY_KEYS.get(kind, "kind") in record)):
            return kind
    entries = [p for p in path.iterdir() if p.name != LOCK_FILE]
    folders = [p for p in entries if p.is_dir()]
    if folders and all(p.name in ("index.html", "batch.json") or (p.is_dir() and folder_kind(p) == RUN_KIND)
                       for p in entries):
        return BATCH_KIND  # nothing in it but run folders (and the batch's index): an earlier batch
    return None


def is_empty(path: Path) -> bool:
    """Whether a folder holds nothing but, perhaps, a lock file."""
    return not any(p.name != LOCK_FILE for p in path.iterdir())


def mark_folder(path: Path, kind: str) -> None:
    """Make ``path`` (created when absent) an output folder of ``kind``: its marker file is written
    unless it is there already.  A run folder's marker is its ``settings.json``, which the run completes."""
    from m3vsnet.runtime.formats.atomic import atomic_write_text

    path.mkdir(parents=True, exist_ok=True)
    marker = path / MARKER_FILES[kind]
    if folder_kind(path) == kind and marker.is_file():
        return
    atomic_write_text(marker, json.dumps({"kind": kind}, indent=1) + "\n")


class FolderLocked(InputError):
    """Another process holds the lock of an output folder (:class:`RunLock`)."""

    def __init__(self, message: str, folder: Path):
        super().__init__(message, folder)
        self.folder = Path(folder)


class RunLock:
    """An exclusive lock on an output folder for the life of a run (a context manager).

    ``RunLock(folder).acquire()`` raises :class:`InputError` naming the process that holds it.  The lock
    file is removed on release; one a killed process left behind is taken over.
    """

    def __init__(self, folder: Path, what: str = "folder"):
        self.folder = Path(folder)
        self.path = self.folder / LOCK_FILE
        self.what = what
        self._fd: int | None = None

    def acquire(self) -> "RunLock":
        try:
            import fcntl
        except ImportError:  # pragma: no cover - not a POSIX system: no locking
            return self
        self.folder.mkdir(parents=True, exist_ok=True)
        while True:
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                holder = self._holder(fd)
                os.close(fd)
                raise FolderLocked(f"another m3vsnet run is writing this {self.what} ({holder}); wait for it to "
                                   f"finish or give another --out", self.folder) from None
            try:  # the file may have been removed by the previous holder between our open and lock: retry
                same = os.fstat(fd).st_ino == os.stat(self.path).st_ino
            except FileNotFoundError:
                same = False
            if same:
                break
            os.close(fd)
        os.ftruncate(fd, 0)
        os.write(fd, f"{os.getpid()} {socket.gethostname()}\n".encode())
        self._fd = fd
        return self

    @staticmethod
    def _holder(fd: int) -> str:
        try:
            pid, host = os.pread(fd, 200, 0).decode(errors="replace").split()[:2]
        except (OSError, ValueError):
            return "pid unknown"
        return f"pid {pid} on {host}"

    def release(self) -> None:
        if self._fd is None:
            return
        try:
            os.unlink(self.path)
        except FileNotFoundError:
            pass
        os.close(self._fd)  # closing drops the flock
        self._fd = None

    def __enter__(self) -> "RunLock":
        return self.acquire()

    def __exit__(self, *exc) -> None:
        self.release()


class FolderClaims:
    """The output folders a command writes, each created, marked (:func:`mark_folder`) and locked
    (:class:`RunLock`) the first time it is needed, so a command that fails its checks leaves nothing
    behind.  A context manager: every lock is released when it ends."""

    def __init__(self):
        self._locks: dict[Path, RunLock] = {}

    def take(self, path: Path, kind: str, what: str = "folder") -> Path:
        """``path``, created, marked as ``kind`` and locked by this command (once; later calls return it)."""
        path = Path(path)
        if path not in self._locks:
            self._locks[path] = RunLock(path, what).acquire()
            mark_folder(path, kind)
        return path

    def release(self, path: Path) -> None:
        lock = self._locks.pop(Path(path), None)
        if lock is not None:
            lock.release()

    def __enter__(self) -> "FolderClaims":
        return self

    def __exit__(self, *exc) -> None:
        for path in list(self._locks)[::-1]:
            self.release(path)
