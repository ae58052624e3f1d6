"""Errors raised for bad input; the CLI prints them without a traceback."""


class InputError(ValueError):
    """Bad input: the message names the file, key or option at fault."""


def require(ok: bool, option: str, rule: str, value: object) -> None:
    """``InputError("OPTION must be RULE, got VALUE")`` unless ``ok``: the range checks of the typed configs,
    which name the command-line option a user sets (``--episodes``), so the CLI can print them as they are."""
    if not ok:
        raise InputError(f"{option} must be {rule}, got {value!r}")
