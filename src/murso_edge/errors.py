"""Exception types for expected failures: the CLI turns each into one line on stderr and a documented exit code.

An expected failure is one a user can fix (a bad file, field, flag or path) or chose (an interrupt); everything
else keeps its traceback, because that is a bug report.
"""


class UserError(Exception):
    """Bad input from the user (a file, a field, a flag): reported as one line, never as a traceback."""


class BadDataError(UserError, ValueError):
    """Data that is not what it claims (NaN/Inf, an undecodable image, a path escaping its folder).

    Also a ``ValueError`` so that library callers catching the numeric error they used to get keep working.
    """


class Terminated(KeyboardInterrupt):
    """SIGTERM (a CI cancel, ``timeout``), raised like Ctrl-C so every ``finally`` and context manager cleans up."""

    def __init__(self, signum: int = 15) -> None:
        super().__init__(f"signal {signum}")
        self.signum = signum
