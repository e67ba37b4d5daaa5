"""The one exception type for user mistakes: the CLI turns it into one line on stderr and exit code 2."""


class UserError(Exception):
    """Bad input from the user (a file, a field, a flag): reported as one line, never as a traceback."""
