"""A stop asked for by a signal (SIGTERM), honoured between views.

The command's signal handler calls :func:`request_stop`.  Outside a view it raises :class:`Terminated` at
once; while the main thread computes a view (inside :func:`finishing_view`) the first request is noted and
the view is finished (its depth map written, the run's record updated), then :class:`Terminated` is raised
where the block ends, so the next view never starts.  A second request while the view runs stops at once.
Only the main thread's views defer a stop (the signal handler runs there).
"""

from __future__ import annotations

import contextlib
import logging
import threading
from collections.abc import Iterator

log = logging.getLogger("m3vsnet")

_local = threading.local()


class Terminated(BaseException):
    """SIGTERM arrived (a scheduler or ``kill``): the command stops as it would on Ctrl-C.  A
    ``BaseException``, like ``KeyboardInterrupt``, so that no handler of a scene's errors (a batch goes on past
    a failed scene) takes it for that scene's fault: the whole command stops, with exit status 143."""


def request_stop(name: str = "SIGTERM") -> None:
    """Stop the command: after the view the calling (main) thread computes, or now (:class:`Terminated`)
    when it computes none or a stop was asked for already."""
    if getattr(_local, "depth", 0) and not getattr(_local, "pending", False):
        _local.pending = True
        log.warning("%s: stopping after the current view (%s again stops at once)", name, name)
        return
    _local.pending = False
    raise Terminated()


@contextlib.contextmanager
def finishing_view() -> Iterator[None]:
    """The computation of one view, written and recorded: a stop asked for meanwhile (:func:`request_stop`)
    waits for its end, then raises :class:`Terminated` (also when the view failed: the stop was asked for)."""
    _local.depth = getattr(_local, "depth", 0) + 1
    try:
        yield
    finally:
        _local.depth -= 1
        if _local.depth == 0 and getattr(_local, "pending", False):
            _local.pending = False
            raise Terminated()  # noqa: B012 - the stop asked for replaces the view's own error, if any
