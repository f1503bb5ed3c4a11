"""The CLI's one error type, importable without the parser (and without a __main__ copy)."""


class CliError(Exception):
    """A user-facing error: printed as one line, exit code 2, never a traceback."""
