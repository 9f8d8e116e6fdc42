"""Typed option records that reject unknown keys, naming the valid ones.

The pattern follows polyscope-py's keyword checking: a misspelt option is an
error, never silently ignored.
"""
from __future__ import annotations

import dataclasses
import math
import numbers
import re
from typing import Any, Mapping, TypeVar

from .errors import OptionsError

T = TypeVar("T")


def check_keys(given: Mapping[str, Any] | set | list, valid, what: str, noun: str = "option") -> None:
    """Raise :class:`OptionsError` if ``given`` holds a key not in ``valid``.

    Parameters
    ----------
    given : mapping or iterable of str
        Keys supplied by the user.
    valid : iterable of str
        Accepted keys.
    what : str
        Name of the option group for the message.
    noun : str
        What a key is, for the message ("option", "handle", ...).
    """
    valid = sorted(valid)
    unknown = sorted(set(given) - set(valid))
    if unknown:
        raise OptionsError(
            f"{what}: unknown {noun}(s) {', '.join(map(repr, unknown))}; "
            f"valid {noun}s are {', '.join(valid)}"
        )


def options_from_dict(cls: type[T], values: Mapping[str, Any] | None, what: str | None = None) -> T:
    """Build the dataclass ``cls`` from ``values``, rejecting unknown keys.

    Values are converted to the type of the field's default where that is a
    plain scalar (``int``, ``float``, ``bool``, ``str``), so JSON/TOML input
    with ``1`` for a float field works, while ``"abc"`` or ``"6"`` for a number, ``true``
    for a number (Python's ``bool`` is an ``int``), ``1.5`` for an int and a float that is
    not finite (Python's JSON reader takes ``NaN`` and ``Infinity``) fail.
    """
    values = dict(values or {})
    fields = {f.name: f for f in dataclasses.fields(cls)}
    check_keys(values, fields, what or cls.__name__)
    out = {}
    for name, val in values.items():
        default = fields[name].default
        if isinstance(default, bool):
            if not isinstance(val, bool):
                raise OptionsError(f"{what or cls.__name__}: option {name!r} must be true or false, got {val!r}")
        elif isinstance(default, (int, float)):
            integer = isinstance(default, int)
            conv = None
            if is_number(val):
                try:
                    conv = type(default)(val)
                except (ValueError, OverflowError):  # int(nan), int(inf); an integer too large for a float
                    pass
            if conv is not None and not integer and not math.isfinite(conv):
                raise OptionsError(f"{what or cls.__name__}: option {name!r} must be finite, got {val!r}")
            if conv is None or conv != val:
                raise OptionsError(f"{what or cls.__name__}: option {name!r} must be "
                                   f"{'an integer' if integer else 'a float'}, got {val!r}")
            val = conv
        elif isinstance(default, str) and not isinstance(val, str):
            raise OptionsError(f"{what or cls.__name__}: option {name!r} must be a string, got {val!r}")
        out[name] = val
    return cls(**out)


def one_of(value, choices, what: str, note: str = "") -> str:
    """``value`` if it is one of the names ``choices`` (a JSON list or object there is not a name, not a TypeError).

    Raises
    ------
    OptionsError
        ``{what} must be one of a, b, c{note}, got {value!r}``.
    """
    if not isinstance(value, str) or value not in choices:
        raise OptionsError(f"{what} must be one of {', '.join(choices)}{note}, got {value!r}")
    return value


#: Longest handle or pose parameter name.
MAX_NAME = 64


def is_name(value) -> bool:
    """A handle or pose parameter name: a string of 1 to :data:`MAX_NAME` printable characters, not all blank.

    Names end up in messages, the viewer's panels and preset files; a newline in one split a one-line error.
    """
    return isinstance(value, str) and 0 < len(value) <= MAX_NAME and value.isprintable() and bool(value.strip())


def is_number(value) -> bool:
    """A real number, not a bool (Python's bool is an int): JSON's numbers, and numpy's."""
    return isinstance(value, numbers.Real) and not isinstance(value, bool)


def is_integer(value) -> bool:
    """A JSON integer (not a bool)."""
    return isinstance(value, int) and not isinstance(value, bool)


def is_finite_number(value, limit: float = math.inf) -> bool:
    """A finite JSON number (not a bool) of magnitude at most ``limit``."""
    try:
        return is_number(value) and math.isfinite(float(value)) and abs(float(value)) <= limit
    except OverflowError:  # an integer too large for a float
        return False


def is_number_list(value, count: int, limit: float = math.inf) -> bool:
    """A JSON list of ``count`` finite numbers of magnitude at most ``limit``."""
    return isinstance(value, list) and len(value) == count and all(is_finite_number(v, limit) for v in value)


#: The largest float32 (numbers the networks compute in): codes, rest positions and views beyond it are refused.
FLOAT32_MAX = 3.4028234663852886e38

#: Runs of this many digits or more are shortened in messages (``--count`` given 400 nines echoed them all).
LONG_NUMBER = 32


def shorten_numbers(text: str) -> str:
    """``text`` with every run of :data:`LONG_NUMBER` digits or more shortened to its first digits and its length,
    ``99999999... (400 digits)``."""
    return re.sub(rf"\d{{{LONG_NUMBER},}}", lambda m: f"{m[0][:8]}... ({len(m[0]):,} digits)", text)


def shown(value, width: int = 60) -> str:
    """``repr(value)``, cut to about ``width`` characters for a one-line message (a list of 400 indices given
    where 3 coordinates belong printed all 400); long numbers shortened first (:func:`shorten_numbers`), so
    that the cut does not hide their length."""
    text = shorten_numbers(repr(value))
    if len(text) <= width:
        return text
    cut = text.rfind(", ", 0, width - 5)
    return text[:cut] + ", ...]" if isinstance(value, list) and cut > 0 else text[:width - 4] + " ..."


def finite_number(value, what: str, limit: float = math.inf) -> float:
    """``value`` as a float if it is a finite JSON number of magnitude at most ``limit``.

    Raises
    ------
    OptionsError
        Naming ``what`` and the value.
    """
    if not is_finite_number(value, limit):
        raise OptionsError(f"{what} must be a number{_within(limit)}, got {shown(value)}")
    return float(value)


def finite_numbers(value, count: int, what: str, limit: float = math.inf) -> tuple[float, ...]:
    """``value`` as ``count`` floats if it is a list of that many finite JSON numbers (see :func:`finite_number`).

    Raises
    ------
    OptionsError
        Naming ``what`` and the value.
    """
    if not is_number_list(value, count, limit):
        raise OptionsError(f"{what} must be a list of {count} numbers{_within(limit)}, got {shown(value)}")
    return tuple(float(v) for v in value)


def _within(limit: float) -> str:
    return "" if limit == math.inf else f" of magnitude at most {limit:.3g}"
