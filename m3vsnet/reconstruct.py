"""``m3vsnet reconstruct`` on this machine: the batch's scenes one after the other.

The scenes, their jobs and the batch's records are the batch core's (:mod:`m3vsnet.batch`); this runner
only takes the batch folder's lock, runs each scene's :class:`~m3vsnet.batch.SceneJob` in turn and
reports.  With no input it runs the built-in demo: a synthetic scene (made once, then reused from the
cache), reconstructed with the bundled model, fused, and scored against its exact ground truth.
``--resume`` redoes nothing complete; ``--shard I/N`` takes every N-th scene so a batch can be split
across machines.
"""

from __future__ import annotations

import logging
from pathlib import Path

from m3vsnet.batch import (ReconstructOptions, SceneInput, SceneJob, SceneOutcome, failed_outcome, finish_batch,
                           plan_batch, write_batch_index, write_batch_record)
from m3vsnet.runtime.runs.ownership import BATCH_KIND, FolderClaims, FolderLocked

log = logging.getLogger("m3vsnet")


def reconstruct_scene(scene: SceneInput, out_root: Path, options: ReconstructOptions,
                      claims: FolderClaims | None = None) -> SceneOutcome:
    """All stages for one scene (:class:`SceneJob`); raises on failure.  Its run folder's lock is released
    when it ends."""
    if claims is None:
        with FolderClaims() as own:
            return reconstruct_scene(scene, out_root, options, own)
    job = SceneJob(scene, out_root, options, claims)
    try:
        return job.run()
    finally:
        claims.release(job.run_dir)


def run_batch(scenes: list[SceneInput], out_root: Path, options: ReconstructOptions,
              claims: FolderClaims) -> list[SceneOutcome]:
    """Every scene in turn; a scene that fails (bad input, a full disk, memory, an engine error) is
    reported with its reason and the batch goes on."""
    outcomes = []
    for number, scene in enumerate(scenes, 1):
        log.info("[%d/%d] %s (%s)", number, len(scenes), scene.name, scene.kind)
        try:
            outcome = reconstruct_scene(scene, out_root, options, claims)
        except Exception as err:  # noqa: BLE001 - one scene's fault must not stop the batch
            if options.demo or (isinstance(err, FolderLocked) and err.folder == out_root):  # another run has the batch
                raise
            outcome = failed_outcome(scene, out_root, err)
        outcomes.append(outcome)
    return outcomes


def reconstruct(options: ReconstructOptions) -> int:
    """``reconstruct [INPUT...]`` on this machine: every check first, then the scenes; the exit status."""
    out_root, scenes = plan_batch(options)
    with FolderClaims() as claims:
        if out_root.is_dir():  # an existing batch folder is locked before any work (a second run stops here)
            claims.take(out_root, BATCH_KIND, "batch folder")
        outcomes = run_batch(scenes, out_root, options, claims)
        if out_root.is_dir():  # a batch whose every scene failed its checks leaves nothing behind
            write_batch_record(outcomes, out_root, options.shard)
            write_batch_index(outcomes, out_root)
    return finish_batch(outcomes, out_root, options.demo)
