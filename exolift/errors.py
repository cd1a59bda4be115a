"""The one base class for errors that the command line reports as a one-line reason.

Raise a subclass (or ``ExoliftError`` itself) with a message that names the problem and the
fix; ``exolift`` prints ``exolift: error: <message>`` and exits with status 2.
"""

from __future__ import annotations


class ExoliftError(Exception):
    """Bad input or a failed run that the user can act on."""


class DivergenceError(ExoliftError):
    """A simulation blew up (NaN, energy blow-up, body through the floor); no results written."""


class InvalidInputError(ExoliftError, ValueError):
    """A value given to exolift (a parameter, a config entry, a data file) is out of its domain.

    Also a ``ValueError``, so callers that catch the built-in keep working.
    """


class InvalidKeyError(ExoliftError, KeyError):
    """A name given to exolift (a segment, a muscle, a box) is not one it knows."""

    def __str__(self) -> str:  # KeyError would quote the whole message
        return str(self.args[0]) if self.args else ""


class MissingFileError(ExoliftError, FileNotFoundError):
    """A file named by the user, or one that ships with exolift, does not exist."""
