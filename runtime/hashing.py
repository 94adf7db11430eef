"""Content hashes of files, for every room: the SHA-256 of a model or checkpoint (what a record names it
by) and the fingerprint of an input (size, modification time and BLAKE2b hash: what ``--resume`` compares,
for a run's views (:mod:`m3vsnet.runtime.runs.fingerprint`) and for a video's frames)."""

from __future__ import annotations

import hashlib
import os

#: Bytes read at a time.
BLOCK_SIZE = 1 << 20
#: BLAKE2b digest size in bytes (128 bits: collisions are not a concern for change detection).
DIGEST_SIZE = 16


def file_sha256(path: str | os.PathLike) -> str:
    """Hex SHA-256 of a file's content (a model of a few MB hashes in milliseconds)."""
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for block in iter(lambda: handle.read(BLOCK_SIZE), b""):
            digest.update(block)
    return digest.hexdigest()


def file_fingerprint(path: str | os.PathLike) -> dict:
    """``{"size", "mtime_ns", "blake2b"}`` of a file's current content."""
    digest = hashlib.blake2b(digest_size=DIGEST_SIZE)
    with open(path, "rb") as handle:
        info = os.fstat(handle.fileno())
        for block in iter(lambda: handle.read(BLOCK_SIZE), b""):
            digest.update(block)
    return {"size": info.st_size, "mtime_ns": info.st_mtime_ns, "blake2b": digest.hexdigest()}
