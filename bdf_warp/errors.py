"""Errors shared across the library (kept here so no module imports the command line for them)."""


class UsageError(Exception):
    """Bad paths, formats or arguments given to a command: the CLI prints it and exits with 2."""
