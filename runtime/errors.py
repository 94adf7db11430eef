"""The one exception type for bad input (files, numbers, scenes, models)."""

from __future__ import annotations

import os


class InputError(Exception):
    """Bad input: names the file (when there is one) and what is wrong with it.

    ``str(err)`` is a single line ``"<path>: <message>"`` fit to show a user as is.
    The CLI turns it into that line on stderr and exit status 2, never a traceback.
    """

    def __init__(self, message: str, path: str | os.PathLike | None = None):
        self.path = None if path is None else os.fspath(path)
        self.message = " ".join(str(message).split())
        super().__init__(f"{self.path}: {self.message}" if self.path else self.message)
