"""Exception hierarchy of hccbench.

Every error that a user can cause derives from :class:`HccbenchError` and renders as one line that names
the bad value and, where there is a finite set, the valid ones. The CLI turns these into exit code 2.
"""

from __future__ import annotations

import difflib
from collections.abc import Sequence

# Exit codes of the ``hccbench`` command (documented in the README's Usage section).
EXIT_OK = 0
EXIT_ERROR = 1  # an error that is not the user's (a plugin that fails to load, a report that cannot be written)
EXIT_USAGE = 2  # bad input: one line on stderr naming the bad value and the valid ones
EXIT_FAILED_CELLS = 3  # the run finished but some cells failed (their statuses are in the store and the report)
EXIT_INTERRUPTED = 130  # Ctrl-C or SIGTERM; completed cells are kept


class HccbenchError(Exception):
    """Root of all hccbench errors."""


class UsageError(HccbenchError):
    """Bad user input (CLI flags, impossible parameters)."""


class UnknownPluginError(UsageError, KeyError):
    """A plugin name that no installed distribution registers.

    Attributes:
        kind: Registry kind (``"robots"``, ``"tasks"``, ``"controllers"``, ``"solvers"``).
        name: The unknown name.
        available: The registered names.
        close: The closest registered name ("" if none is close).
    """

    def __init__(self, kind: str, name: str, available: Sequence[str]):
        self.kind, self.name, self.available = kind, name, sorted(available)
        close = difflib.get_close_matches(name, self.available, n=1)
        self.close = close[0] if close else ""  # the closest registered name, "" if none is close
        hint = f" Did you mean '{close[0]}'?" if close else ""
        singular = kind[:-1] if kind.endswith("s") else kind
        msg = (
            f"{singular} '{name}' is not registered (available: {', '.join(self.available) or 'none'});"
            f"{hint} {kind} come from entry-point group 'hccbench.{kind}'."
        )
        super().__init__(msg)

    def __str__(self) -> str:  # KeyError would quote the message
        return str(self.args[0])


class PluginLoadError(HccbenchError):
    """A registered plugin whose import or construction failed.

    Attributes:
        kind: Registry kind.
        name: Plugin name.
        distribution: The distribution that registered it.
        reason: One-line reason.
    """

    def __init__(self, kind: str, name: str, distribution: str, reason: str):
        self.kind, self.name, self.distribution, self.reason = kind, name, distribution, reason
        super().__init__(f"{kind[:-1]} '{name}' (from {distribution}) failed to load: {reason}")


class TaskFileError(UsageError):
    """A malformed task file: names the file, the key and what was expected."""

    def __init__(self, path: str, key: str, problem: str):
        self.path, self.key, self.problem = path, key, problem
        super().__init__(f"{path}: key '{key}': {problem}")
