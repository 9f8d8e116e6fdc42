"""Exception types whose messages are one clear line for the user.

Every error that reaches a command-line entry point is an :class:`NJFError`;
``main.py`` prints ``str(err)`` and exits non-zero, never a traceback.
"""


class NJFError(Exception):
    """Base class: the message is a single line naming the input and the problem."""


class MeshError(NJFError):
    """A mesh file cannot be read or is not usable (``"path: problem"``)."""


class ModelFileError(NJFError):
    """A model file is of the wrong kind, truncated, or does not fit the request."""


class CacheError(NJFError):
    """An on-disk cache entry is unreadable or stale (callers rebuild it)."""


class OptionsError(NJFError, ValueError):
    """Unknown or mistyped option keys; the message lists the valid ones."""
