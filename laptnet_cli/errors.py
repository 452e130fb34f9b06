"""The one exception type for problems a user can fix (bad input, mismatched configs).

The CLI prints its message as a single line and exits non-zero; no traceback unless --debug.
Messages name the file or option and the reason, e.g. ``scene.json: missing field 'token'``.
"""


class LaptnetError(Exception):
    """A user-facing error: its message is one line meant for a person."""
