"""The one base of every error drhcc reports to its user as one line."""

from __future__ import annotations


class DrhccError(Exception):
    """An error whose message says what is wrong and how to fix it, in one line.

    ``exit_code`` is the exit status of the ``drhcc`` command that it ends: 2 for bad
    input (the default), 1 for a failure of the run itself. Subclasses also derive from
    the builtin they stand for (ValueError, RuntimeError), so ``except ValueError`` keeps
    catching them.
    """

    exit_code: int = 2
