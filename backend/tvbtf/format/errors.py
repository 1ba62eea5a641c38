"""The one error type every tvbtf stage raises for bad input.

It names the file (or field) and the problem in one line, so the CLI and the
Blender add-on can show it without a traceback.
"""

from __future__ import annotations

import os


class TvbtfError(Exception):
    """Bad input: `source` is the file, folder or field, `problem` what is wrong with it."""

    def __init__(self, source: str | os.PathLike, problem: str):
        self.source = os.fspath(source)
        self.problem = problem
        super().__init__(f"{self.source}: {problem}")

    def __reduce__(self):
        # rebuilt from both fields, so the error survives the trip back from a worker process
        return (type(self), (self.source, self.problem))


class PackageError(TvbtfError):
    """A TV-BTF package (folder, .tvbtf zip or Bonn .btf) is malformed or unsafe."""
