"""Small typed checkers for every value exolift takes from outside (config keys, flags, files).

Each checker returns the value in its canonical type (``number`` a ``float``, or an ``int``
with ``integer=True``; ``boolean`` a ``bool``; ...) or raises a one-line
:class:`~exolift.errors.InvalidInputError` (or the ``error`` class given, which should be an
:class:`~exolift.errors.ExoliftError`) naming the key, the value, the allowed range and the fix:

    >>> number("bpm", 200.0, ge=10, le=80)
    Traceback (most recent call last):
    ...
    exolift.errors.InvalidInputError: bpm must be in [10, 80], got 200.0; pass a number in [10, 80]

The per-field rules live next to the dataclasses they guard (``MotionParams``, ``LawParams``,
``TrialOptions``, ``TrialSpec``, ``CampaignDesign``), so they hold for Python callers too; the
``--config`` loader adds the file, section and key in front.
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Callable, Iterable
from typing import Any

from exolift.errors import ExoliftError, InvalidInputError

__all__ = [
    "boolean",
    "check_fields",
    "choice",
    "number",
    "optional",
    "shown",
    "string_list",
]


def shown(value: Any, limit: int = 60) -> str:
    """``repr(value)`` on one short line (long values are cut)."""
    text = " ".join(repr(value).split())
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _g(x: float) -> str:
    return f"{x:g}" if isinstance(x, float) else str(x)


def _range_text(gt, ge, lt, le) -> str:
    lo = ge if ge is not None else gt
    hi = le if le is not None else lt
    if lo is not None and hi is not None:
        left = "[" if ge is not None else "("
        right = "]" if le is not None else ")"
        return f"in {left}{_g(lo)}, {_g(hi)}{right}"
    if gt is not None:
        return "a positive number" if gt == 0 else f"greater than {_g(gt)}"
    if ge is not None:
        return f"at least {_g(ge)}"
    if lt is not None:
        return f"less than {_g(lt)}"
    if le is not None:
        return f"at most {_g(le)}"
    return ""


def number(
    key: str,
    value: Any,
    *,
    finite: bool = True,
    gt: float | None = None,
    ge: float | None = None,
    lt: float | None = None,
    le: float | None = None,
    integer: bool = False,
    why: str = "",
    fix: str = "",
    error: type[ExoliftError] = InvalidInputError,
) -> float | int:
    """``value`` as a ``float`` (``int`` with ``integer=True``) inside the given bounds.

    Booleans and strings are refused (``"3"`` is not 3); with ``integer=True`` a float is
    accepted only if it is a whole number (``3.0``). ``why`` explains a bound (shown in
    parentheses), ``fix`` replaces the default advice.
    """
    kind = "an integer" if integer else "a number"
    rng = _range_text(gt, ge, lt, le)
    advice = fix or f"pass {kind}" + (f" {rng}" if rng else "")
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise error(f"{key} must be {kind}, got {shown(value)} ({type(value).__name__}); {advice}")
    if isinstance(value, numbers.Integral):
        value = int(value)
    else:
        value = float(value)
        if math.isnan(value):
            raise error(f"{key} must be a finite number, got nan; {advice}")
        if finite and math.isinf(value):
            raise error(f"{key} must be a finite number, got {value!r}; {advice}")
    if integer and isinstance(value, float):
        if not value.is_integer():
            raise error(f"{key} must be a whole number, got {value!r}; {advice}")
        value = int(value)
    elif not integer:
        value = float(value)
    bad = (
        (gt is not None and not value > gt)
        or (ge is not None and not value >= ge)
        or (lt is not None and not value < lt)
        or (le is not None and not value <= le)
    )
    if bad:
        because = f" ({why})" if why else ""
        raise error(f"{key} must be {rng}{because}, got {shown(value)}; {advice}")
    return value


def boolean(key: str, value: Any, *, error: type[ExoliftError] = InvalidInputError) -> bool:
    """``value`` if it is ``True`` or ``False`` (not ``"off"``, not 0)."""
    if not isinstance(value, bool):
        raise error(f"{key} must be true or false, got {shown(value)}; pass true or false")
    return value


def choice(
    key: str,
    value: Any,
    options: Iterable,
    *,
    error: type[ExoliftError] = InvalidInputError,
    what: str = "",
):
    """``value`` if it is one of ``options`` (compared by equality and type family)."""
    opts = tuple(options)
    ok = (
        not isinstance(value, bool)
        and isinstance(value, str | int | float)
        and isinstance(value, str) == isinstance(opts[0], str)
        and value in opts
    )
    if not ok:
        names = ", ".join(_g(o) for o in opts)
        label = what or key
        raise error(f"unknown {label} {shown(value)} for {key}; use one of {names}")
    return value


def string_list(
    key: str,
    value: Any,
    options: Iterable[str] | None = None,
    *,
    error: type[ExoliftError] = InvalidInputError,
) -> tuple[str, ...]:
    """A list or tuple of strings (each one of ``options`` when given) as a tuple."""
    if isinstance(value, str) or not isinstance(value, list | tuple):
        raise error(f'{key} must be a list of names, got {shown(value)}; pass e.g. {key} = ["..."]')
    out = []
    for v in value:
        if not isinstance(v, str):
            raise error(f"{key} must hold names (strings), got {shown(v)}; pass names in quotes")
        if options is not None and v not in tuple(options):
            raise error(f"unknown {key} entry {v!r}; use any of {', '.join(options)}")
        out.append(v)
    return tuple(out)


def optional(rule: Callable[[str, Any], Any]) -> Callable[[str, Any], Any]:
    """A rule that also lets ``None`` through."""

    def check(key: str, value: Any):
        return None if value is None else rule(key, value)

    return check


def check_fields(obj: Any, rules: dict[str, Callable[[str, Any], Any]]) -> None:
    """Apply ``rules`` (field -> ``rule(key, value)``) to a dataclass instance, storing each
    canonical value back (frozen dataclasses included)."""
    for name, rule in rules.items():
        object.__setattr__(obj, name, rule(name, getattr(obj, name)))
