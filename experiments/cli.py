"""key=value command lines, shared by every experiment script.

Each script declares DEFAULTS (name -> default value, whose type is the option's type) and
DOCS (name -> one-line doc). Bad input ends the program with a one-line error naming the bad
value and the valid choices (SystemExit with a message: exit status 1, no traceback).
"""

from __future__ import annotations

import difflib
import sys

_TRUE, _FALSE = ("true", "1", "yes"), ("false", "0", "no")
HELP_WORDS = ("help", "--help", "-h")
"""Any of these words prints every option with its doc instead of running."""


def _convert(key: str, value: str, default):
    if isinstance(default, bool):
        if value.lower() in _TRUE:
            return True
        if value.lower() in _FALSE:
            return False
        raise SystemExit(f"error: {key} must be true or false, got {value!r}")
    if isinstance(default, tuple):
        try:
            return tuple(int(x) for x in value.split(",") if x.strip())
        except ValueError:
            raise SystemExit(
                f"error: {key} must be comma-separated integers, got {value!r}") from None
    for kind, word in ((int, "an integer"), (float, "a number")):
        if isinstance(default, kind):
            try:
                return kind(value)
            except ValueError:
                raise SystemExit(f"error: {key} must be {word}, got {value!r}") from None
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
        key, sep, value = arg.partition("=")
        if not sep:
            raise SystemExit(f"error: expected key=value, got {arg!r} (try: help)")
        if key not in defaults:
            close = difflib.get_close_matches(key, defaults, n=3) or list(defaults)
            raise SystemExit(f"error: unknown option {key!r}; valid: {', '.join(close)}")
        value = _convert(key, value, defaults[key])
        numeric = isinstance(value, (int, float)) and not isinstance(value, bool)
        default = defaults[key]
        signed_default = isinstance(default, (int, float)) and default < 0
        if numeric and value < 0 and key not in signed and not signed_default:
            raise SystemExit(f"error: {key} must not be negative, got {value}")
        if isinstance(value, tuple) and any(v < 0 for v in value):
            raise SystemExit(f"error: {key} must not be negative, got {arg.partition('=')[2]}")
        if key in choices and value not in choices[key]:
            close = difflib.get_close_matches(str(value), choices[key], n=3) or choices[key]
            raise SystemExit(f"error: unknown {key} {value!r}; valid: {', '.join(close)}")
        cfg[key] = value
    return cfg
