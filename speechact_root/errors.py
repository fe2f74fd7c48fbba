"""Error types shared by every package (``speechact.errors``; ``speechact.errors`` re-exports them).

``InputError`` is for problems with what the user gave us (a file, a key, a value). The CLI
prints its message as one line and exits with status 2, never a traceback.
"""


class InputError(ValueError):
    """Bad user input: the message names the file, key or value and what was expected."""


class NotBuiltError(RuntimeError):
    """A command or option that is planned but not implemented yet (exit status 3)."""


def reject_unknown_keys(source: str, data, allowed: list[str]) -> None:
    """A config mapping read from ``source`` may only hold ``allowed`` keys: else InputError
    naming the source, the first unknown key and the allowed names."""
    if not isinstance(data, dict):
        raise InputError(f"{source}: expected a mapping, got {type(data).__name__}")
    unknown = sorted(set(data) - set(allowed))
    if unknown:
        raise InputError(f"{source}: unknown key {unknown[0]!r}; allowed: {', '.join(allowed)}")
