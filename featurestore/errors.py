"""Errors raised for bad input; the CLI prints them without a traceback."""


class InputError(ValueError):
    """Bad input: the message names the file, key or option at fault."""
