"""key=value command lines, shared by every experiment script.

Each script declares DEFAULTS (name -> default value, whose type is the option's type) and
DOCS (name -> one-line doc). Bad input ends the program with a one-line error naming the bad
value and the valid choices (SystemExit with a message: exit status 1, no traceback).
"""

from __future__ import annotations

import difflib
import math
import sys

_TRUE, _FALSE = ("true", "1", "yes"), ("false", "0", "no")
HELP_WORDS = ("help", "--help", "-h")
"""Any of these words prints every option with its doc instead of running."""


INT_LIMIT = 2**63 - 1
"""Largest integer option accepted (int64): a larger one cannot reach an array."""


def _shown(value: str) -> str:
    """`value` quoted on one line for an error message (a long one cut short)."""
    if len(value) <= 40:
        return repr(value)
    return f"{value[:40]!r}... ({len(value)} characters)"


def _to_int(key: str, text: str) -> int:
    """int(text), or a one-line error past the int64 range (no OverflowError later)."""
    number = int(text)
    if abs(number) > INT_LIMIT:
        raise SystemExit(f"error: {key} is out of range (|value| <= 2**63 - 1), "
                         f"got {_shown(text)}")
    return number


def _convert(key: str, value: str, default):
    if isinstance(default, bool):
        if value.lower() in _TRUE:
            return True
        if value.lower() in _FALSE:
            return False
        raise SystemExit(f"error: {key} must be true or false, got {_shown(value)}")
    if isinstance(default, tuple):
        try:
            return tuple(_to_int(key, x) for x in value.split(",") if x.strip())
        except ValueError:
            raise SystemExit(f"error: {key} must be comma-separated integers, "
                             f"got {_shown(value)}") from None
    if isinstance(default, int):
        try:
            return _to_int(key, value)
        except ValueError:  # also past int()'s digit limit
            raise SystemExit(
                f"error: {key} must be an integer, got {_shown(value)}") from None
    if isinstance(default, float):
        try:
            number = float(value)
        except ValueError:
            raise SystemExit(
                f"error: {key} must be a number, got {_shown(value)}") from None
        # nan slips through every range check (all comparisons are False), and
        # no option means anything by inf (1e400 reads as inf too)
        if not math.isfinite(number):
            raise SystemExit(
                f"error: {key} must be a finite number, got {_shown(value)}")
        return number
    return value


def parse_overrides(argv: list[str], defaults: dict, docs: dict,
                    choices: dict | None = None, signed: tuple = ()) -> dict:
    """Parses `key=value` words over `defaults`; `help` prints every option and exits.

    Numbers must not be negative, except for the keys in `signed` and those whose
    default is negative (a policy's initial log-std).
    """
    cfg = dict(defaults)
    choices = choices or {}
    for arg in argv:
        if arg in HELP_WORDS:
            for k, v in cfg.items():
                print(f"{k}={v}  # {docs[k]}")
            sys.exit(0)
        key, sep, raw = arg.partition("=")
        if not sep:
            raise SystemExit(f"error: expected key=value, got {arg!r} (try: help)")
        if key not in defaults:
            close = difflib.get_close_matches(key, defaults, n=3) or list(defaults)
            raise SystemExit(f"error: unknown option {key!r}; valid: {', '.join(close)}")
        value = _convert(key, raw, defaults[key])
        numeric = isinstance(value, (int, float)) and not isinstance(value, bool)
        default = defaults[key]
        signed_default = isinstance(default, (int, float)) and default < 0
        if numeric and value < 0 and key not in signed and not signed_default:
            raise SystemExit(f"error: {key} must not be negative, got {value}")
        if isinstance(value, tuple) and any(v < 0 for v in value):
            raise SystemExit(f"error: {key} must not be negative, got {_shown(raw)}")
        if key in choices and value not in choices[key]:
            close = difflib.get_close_matches(str(value), choices[key], n=3) or choices[key]
            raise SystemExit(f"error: unknown {key} {value!r}; valid: {', '.join(close)}")
        cfg[key] = value
    return cfg
