"""The error a user can fix: bad input or data, reported as one line naming its source.

Every stage raises a subclass of :class:`InputError` for a problem with what it
was given (a file, a scene value, a table, a frame without disks); anything else
that escapes a stage is a bug. The pipeline records an ``InputError`` as the
frame's one-line error and goes on; the CLI prints it and exits 2.
"""


class InputError(ValueError):
    """A problem with the user's input or data; the message is one line naming its source."""


class OutputError(InputError):
    """An output that cannot be written (disk full, read-only folder); names the file."""


class WorkerError(InputError):
    """A worker process died (killed, out of memory) while reducing a frame."""
