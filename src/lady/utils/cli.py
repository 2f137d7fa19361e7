"""One-line errors for the command-line entry points.

A user's mistake (a missing checkpoint, a bad option value, a corrupt cache file) prints one line,
``error: <what, where, what to do>``, and exits with status 1. ``HYDRA_FULL_ERROR=1`` or
``LADY_DEBUG=1`` (``--debug`` for the argparse commands) lets the exception through with its traceback.
Programming errors (``TypeError``, ``AttributeError``, ...) always keep their traceback.
"""

from __future__ import annotations

import functools
import os
import sys
from collections.abc import Callable
from typing import Any, TypeVar

__all__ = ["USER_ERRORS", "debug_requested", "one_line_errors", "parse_key_values", "report_error"]

F = TypeVar("F", bound=Callable[..., Any])


def _user_errors() -> tuple[type[BaseException], ...]:
    from lady.data.errors import CacheError

    return (ValueError, FileNotFoundError, NotADirectoryError, IsADirectoryError, PermissionError,
            TimeoutError, CacheError)  # fmt: skip


USER_ERRORS = _user_errors()


def debug_requested() -> bool:
    """Whether the user asked for tracebacks (``HYDRA_FULL_ERROR=1`` or ``LADY_DEBUG=1``)."""
    return any(os.environ.get(v, "") not in ("", "0") for v in ("HYDRA_FULL_ERROR", "LADY_DEBUG"))


def _library_origin(err: BaseException) -> str:
    """`` (raised in <module>, called from lady/<file>:<line>; ...)`` when ``err`` was raised inside a
    library rather than by lady's own checks (a bug more often than a user's mistake), else ``""``."""
    import traceback
    from pathlib import Path

    frames = traceback.extract_tb(err.__traceback__) if err.__traceback__ is not None else []
    if not frames:
        return ""
    root = Path(__file__).resolve().parents[1]  # the lady package

    def ours(frame: traceback.FrameSummary) -> bool:
        return Path(frame.filename).resolve().is_relative_to(root)

    if ours(frames[-1]):
        return ""
    parts = Path(frames[-1].filename).parts
    # The library's top-level package (the part after site-packages) or else the file's name.
    lib = parts[parts.index("site-packages") + 1] if "site-packages" in parts[:-1] else Path(parts[-1]).stem
    here = next((f for f in reversed(frames) if ours(f)), None)
    where = ""
    if here is not None:
        where = f", called from lady/{Path(here.filename).resolve().relative_to(root)}:{here.lineno}"
    return f" (raised in {lib}{where}; LADY_DEBUG=1 shows the traceback)"


def report_error(err: BaseException, prog: str | None = None) -> None:
    """Print ``err`` as one ``error:`` line on stderr (its message's lines joined); an error raised inside
    a library names the lady line that called it."""
    text = " ".join(line.strip() for line in str(err).splitlines() if line.strip()) or type(err).__name__
    if isinstance(err, KeyError) and text.startswith("'"):
        text = text.strip("'")
    print(f"{prog + ': ' if prog else ''}error: {text}{_library_origin(err)}", file=sys.stderr)


def one_line_errors(fn: F) -> F:
    """Decorate a Hydra task function: user errors exit 1 with one line unless debugging was asked for."""

    @functools.wraps(fn)
    def wrapped(*args: Any, **kwargs: Any) -> Any:
        try:
            return fn(*args, **kwargs)
        except USER_ERRORS as e:
            if debug_requested():
                raise
            report_error(e)
            sys.exit(1)

    return wrapped  # type: ignore[return-value]


def parse_key_values(
    argv: list[str], defaults: dict[str, Any], prog: str, required: tuple[str, ...] = ()
) -> dict[str, Any]:
    """``key=value`` arguments (the syntax of the Hydra commands) of a command without a Hydra config.

    Keys must be in ``defaults``; a value takes the type of its default (int, float or bool: ``1/0``,
    ``true/false``; a ``None`` default keeps the string). A bad argument exits with one line naming it.
    """
    args = dict(defaults)
    for a in argv:
        key, sep, value = a.partition("=")
        key = key.lstrip("-")
        if not sep or key not in defaults:
            raise SystemExit(f"{prog}: bad argument {a!r}: expected key=value with key in {sorted(defaults)}")
        kind = type(defaults[key])
        try:
            if kind is bool:
                if value.lower() not in ("1", "0", "true", "false"):
                    raise ValueError
                args[key] = value.lower() in ("1", "true")
            elif kind in (int, float):
                args[key] = kind(value)
            else:
                args[key] = value
        except ValueError:
            what = {int: "an integer", float: "a number", bool: "true / false (1 / 0)"}[kind]
            raise SystemExit(f"{prog}: bad argument {a!r}: {key} takes {what}") from None
    missing = [k for k in required if args.get(k) is None]
    if missing:
        raise SystemExit(f"{prog}: missing {', '.join(f'{k}=...' for k in missing)}")
    return args
