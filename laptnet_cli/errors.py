"""The one exception type for problems a user can fix (bad input, mismatched configs).

The CLI prints its message as a single line and exits non-zero; no traceback unless --debug.
Messages name the file or option and the reason, e.g. ``scene.json: missing field 'token'``.
"""


class LaptnetError(Exception):
    """A user-facing error: its message is one line meant for a person."""


def did_you_mean(word: str, choices, cutoff: float = 0.75) -> str:
    """``"; did you mean 'vehicle'?"`` for the close match of a mistyped ``word`` among ``choices`` (difflib's
    ratio >= ``cutoff``), or ``""`` when none is close: what an error about an unknown name appends."""
    import difflib

    close = difflib.get_close_matches(str(word), [str(c) for c in choices], n=1, cutoff=cutoff)
    return f"; did you mean '{close[0]}'?" if close else ""
