"""Which folders are m3vsnet's outputs (marker files) and which run writes one now (locks).

An output folder this project made carries a marker: a run folder (one scene's depth maps, what
``infer`` and each scene of ``reconstruct`` write) a ``settings.json`` with ``"kind": "m3vsnet run"``,
a batch folder (``reconstruct``'s folder above its scenes) a ``batch.json`` with ``"kind": "m3vsnet
batch"``, a pseudo-label folder (``m3vsnet pseudo-label``) a ``pseudo_labels.json`` with ``"kind":
"m3vsnet pseudo-labels"``.  The output guard (:func:`m3vsnet.runtime.runs.guard.check_output_folder`) reads them.

:class:`RunLock` holds a lock on a folder while a command uses it (``fcntl.flock`` on a lock file with the
writer's pid): exclusive while one writes it, shared while commands only read it.  A second command that
would write a locked folder, or read one being written, stops with one line naming the holder; the lock of a
process that died (``kill -9``) is released by the kernel and taken over by the next command.
"""

from __future__ import annotations

import errno
import json
import os
import socket
from pathlib import Path

try:
    import fcntl
except ImportError:  # pragma: no cover - not a POSIX system: no locking
    fcntl = None

from m3vsnet.runtime.errors import InputError
from m3vsnet.runtime.formats.atomic import atomic_write_text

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
    """A lock on an output folder for the life of a command (a context manager): exclusive for a command that
    writes the folder (``infer``, ``reconstruct``, ``fuse``, ``mesh``), shared (``shared=True``) for one that
    only reads it (``export-colmap``): readers run together, a writer alone.

    ``RunLock(folder).acquire()`` raises :class:`FolderLocked` naming the process that writes the folder (or
    that another reads it) and ``hint``, what to do.  The lock file is removed on release by its last holder
    (and the folder's times put back when nothing else changed in it: a command that failed leaves the folder
    as it was); one a killed process left behind is taken over.  A reader of a folder it cannot write (read-only
    storage) reads it unlocked: no m3vsnet command can write there either.
    """

    def __init__(self, folder: Path, what: str = "folder", shared: bool = False,
                 hint: str = "wait for it to finish or give another --out"):
        self.folder = Path(folder)
        self.path = self.folder / LOCK_FILE
        self.what, self.shared, self.hint = what, shared, hint
        self._fd: int | None = None
        self._created: tuple[int, int, int] | None = None  # (atime, mtime) before it made the file, mtime after

    def acquire(self) -> "RunLock":
        if fcntl is None:  # pragma: no cover - not a POSIX system: no locking
            return self
        if not self.shared:
            self.folder.mkdir(parents=True, exist_ok=True)
        while True:
            try:
                before = None if self.path.exists() else os.stat(self.folder)
                fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
            except OSError as err:
                if self.shared and err.errno in (errno.EACCES, errno.EPERM, errno.EROFS):
                    return self  # a folder this user cannot write: nobody of ours writes it now
                raise
            try:
                fcntl.flock(fd, (fcntl.LOCK_SH if self.shared else fcntl.LOCK_EX) | fcntl.LOCK_NB)
            except BlockingIOError:
                doing = "reading" if not self.shared and self._readers_only(fd) else "writing"
                holder = "" if doing == "reading" else f" ({self._holder(fd)})"
                os.close(fd)
                raise FolderLocked(f"another m3vsnet process is {doing} this {self.what}{holder}; {self.hint}",
                                   self.folder) from None
            try:  # the file may have been removed by the previous holder between our open and lock: retry
                same = os.fstat(fd).st_ino == os.stat(self.path).st_ino
            except FileNotFoundError:
                same = False
            if same:
                break
            os.close(fd)
        if before is not None:  # the folder's times before the lock file came, and its mtime just after
            self._created = (before.st_atime_ns, before.st_mtime_ns, os.stat(self.folder).st_mtime_ns)
        if not self.shared:  # the writer's pid, for the message of a command it stops
            os.ftruncate(fd, 0)
            os.write(fd, f"{os.getpid()} {socket.gethostname()}\n".encode())
        self._fd = fd
        return self

    @staticmethod
    def _readers_only(fd: int) -> bool:
        """Whether the lock that stops a writer is held by readers only (a shared lock can be had)."""
        try:
            fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)  # dropped with the descriptor, at once
        except BlockingIOError:
            return False
        return True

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
        if self.shared:  # the last reader removes the file; another still reading keeps it
            try:
                fcntl.flock(self._fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                os.close(self._fd)
                self._fd = None
                return
        try:
            changed = os.stat(self.folder).st_mtime_ns
            os.unlink(self.path)
        except FileNotFoundError:
            changed = None
        else:
            if self._created is not None and changed == self._created[2]:  # nothing but the lock file came
                os.utime(self.folder, ns=self._created[:2])  # and went: the folder is left as it was
        os.close(self._fd)  # closing drops the flock
        self._fd = None

    def __enter__(self) -> "RunLock":
        return self.acquire()

    def __exit__(self, *exc) -> None:
        self.release()


def is_inside(path: str | os.PathLike, folder: str | os.PathLike) -> bool:
    """Whether ``path`` is ``folder`` or lies inside it (links resolved)."""
    inner, outer = os.path.realpath(path), os.path.realpath(folder)
    return inner == outer or inner.startswith(outer.rstrip(os.sep) + os.sep)


def run_folder_lock(run_dir: Path, writes: bool, command: str) -> RunLock:
    """The lock a command working on a run folder it did not make (``fuse``, ``mesh``, ``export-colmap``)
    holds while it works: exclusive where it writes into the folder, shared where it only reads it; either
    way no ``infer`` or ``reconstruct`` writes the folder meanwhile, and it waits for none that does."""
    return RunLock(run_dir, "run folder", shared=not writes,
                   hint=f"wait for it to finish, then run m3vsnet {command} again")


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
