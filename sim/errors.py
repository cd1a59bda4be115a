"""The one base class for errors that the command line reports as a one-line reason.

Raise a subclass (or ``ExoliftError`` itself) with a message that names the problem and the
fix; ``exolift`` prints ``exolift: error: <message>`` and exits with status 2.
"""

from __future__ import annotations


class ExoliftError(Exception):
    """Bad input or a failed run that the user can act on."""


class DivergenceError(ExoliftError):
    """A simulation blew up (NaN, energy blow-up, body through the floor); no results written."""
