"""The shards of a batch (``reconstruct --shard I/N``) and the checks of their merge (``reconstruct --merge``).

Shard ``I`` of ``N`` takes scenes ``I, I+N, I+2N, ...`` of the batch sorted by scene identity (its name in
the batch, then its input's resolved path), so the shards of one run agree on who runs what whatever order
each was given its inputs in.  Each shard's ``batch.json`` carries the batch's whole scene list and the
settings its outputs depend on (:func:`settings_record`, with a fingerprint); :func:`check_shard_records`
refuses a merge of shards that are not of one run: another scene set, other settings, another ``N``, a
shard twice, a scene run by two shards or, every shard there, by none.
"""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import fields
from pathlib import Path
from typing import Any

from m3vsnet.runtime.errors import InputError
from m3vsnet.runtime.hashing import file_sha256

#: Options that change no output of a scene (where it goes, how it is resumed, how it reports, the engine's
#: threads), left out of the settings that shards of one run must share.
NOT_SETTINGS = frozenset({"inputs", "out", "shard", "resume", "overwrite", "quiet", "threads"})


def identity(scene: Any) -> tuple[str, str]:
    """What a scene is sorted by for sharding: its name in the batch, then its input's resolved path."""
    return scene.name, os.path.realpath(scene.path)


def shard_of(scenes: list, shard: tuple[int, int] | None) -> list:
    """The scenes of shard ``(I, N)``: every N-th from the I-th, of the scenes sorted by :func:`identity`
    (all of them, in their given order, when ``shard`` is None)."""
    if shard is None:
        return list(scenes)
    index, count = shard
    return [scene for i, scene in enumerate(sorted(scenes, key=identity)) if i % count == index]


def settings_record(options: Any) -> dict:
    """The options of a ``reconstruct`` (a :class:`~m3vsnet.batch.ReconstructOptions`) its outputs depend
    on, as JSON values; a model or checkpoint by its content's SHA-256 (a copy elsewhere is the same)."""
    record = {}
    for spec in fields(options):
        if spec.name in NOT_SETTINGS:
            continue
        value = getattr(options, spec.name)
        if spec.name in ("model", "adapt_from") and value is not None:
            value = f"sha256:{file_sha256(value)}"
        elif isinstance(value, Path):
            value = str(value)
        elif isinstance(value, tuple):
            value = list(value)
        record[spec.name] = value
    return record


def settings_fingerprint(settings: dict) -> str:
    """A short hex digest of :func:`settings_record`'s record."""
    return hashlib.sha256(json.dumps(settings, sort_keys=True, default=str).encode()).hexdigest()[:16]


def shard_record(scenes: list, options: Any) -> dict:
    """What a shard's ``batch.json`` says of its batch: every scene's name, sorted (not only the shard's), and
    the settings with their fingerprint."""
    settings = settings_record(options)
    return {"batch_scenes": sorted(scene.name for scene in scenes), "settings": settings,
            "settings_sha256": settings_fingerprint(settings)}


def _differences(first: dict, second: dict) -> str:
    keys = sorted(key for key in set(first) | set(second) if first.get(key) != second.get(key))
    return "; ".join(f"{key} {first.get(key)} vs {second.get(key)}" for key in keys)


def _scene_sets(first: list, second: list) -> str:
    only_first, only_second = sorted(set(first) - set(second)), sorted(set(second) - set(first))
    parts = [f"{', '.join(names[:5])}{' ...' if len(names) > 5 else ''} only in {which}"
             for names, which in ((only_first, "the first"), (only_second, "the second")) if names]
    return "; ".join(parts) or "the same scenes under other names"


def check_shard_records(records: dict[Path, dict]) -> None:
    """:class:`InputError` (one line naming the two shard records that disagree and on what) unless the
    sharded ``batch.json`` records in ``records`` (path -> record; records of no shard are left out) are
    shards of one run: each with its scene list and settings (written by this version), the same ``N``,
    scene list and settings, no shard twice, no scene in two shards' rows and, when every shard is there,
    every scene in one."""
    sharded = {path: record for path, record in records.items() if record.get("shard")}
    for path, record in sharded.items():
        if not isinstance(record.get("batch_scenes"), list) or "settings_sha256" not in record:
            raise InputError("records neither the batch's scene list nor its settings (written by an earlier "
                             "version): run that shard again with --resume (complete scenes are kept), then "
                             "merge", path)
    if not sharded:
        return
    first_path, first = next(iter(sharded.items()))
    taken: dict[tuple, Path] = {}
    runs: dict[str, Path] = {}
    count = first["shard"][1]
    for path, record in sharded.items():
        where = f"{first_path} and {path}"
        if record["shard"][1] != count:
            raise InputError(f"{where} are shards of {count} and of {record['shard'][1]}: merge the shards of "
                             f"one run only")
        if record["batch_scenes"] != first["batch_scenes"]:
            sets = _scene_sets(first["batch_scenes"], record["batch_scenes"])
            raise InputError(f"{where} are shards of other scene sets ({sets}): merge the shards of one run only")
        if record["settings_sha256"] != first["settings_sha256"]:
            differ = _differences(first["settings"], record["settings"]) or "another model"
            raise InputError(f"{where} were made with other settings ({differ}): merge the shards of one run "
                             f"only, or run the odd one again with the others' options")
        shard = tuple(record["shard"])
        if shard in taken:
            raise InputError(f"{taken[shard]} and {path} are both shard {shard[0]}/{shard[1]}: remove one")
        taken[shard] = path
        for row in record.get("scenes", []):
            if row.get("name") in runs:
                raise InputError(f"{runs[row['name']]} and {path} both ran scene {row['name']}, which belongs to "
                                 f"one shard: run the shards again with --resume, then merge")
            runs[row.get("name")] = path
    uncovered = [name for name in first["batch_scenes"] if name not in runs]
    if len(taken) == count and uncovered:
        raise InputError(f"no shard ran {', '.join(uncovered[:5])} of the batch this record lists: run the shards "
                         f"again with --resume, then merge", first_path)
