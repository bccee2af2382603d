"""Shared entry-point plumbing: parse, run, and turn known errors into one line and exit 1.

Exit codes: 0 success, 1 a known error (one line on stderr, no traceback), 2 bad usage
(argparse's own convention, and :class:`UsageError` for options that do not go together),
130 interrupted.
"""

from __future__ import annotations

import argparse
import logging
import sys
from collections.abc import Callable, Sequence

from fusionloc.errors import FusionlocError, UsageError

Runner = Callable[[argparse.Namespace], int]


def run_main(parser: argparse.ArgumentParser, runner: Runner, argv: Sequence[str] | None) -> int:
    """Parse ``argv`` with ``parser`` and call ``runner``; map known errors to exit status 1, options
    that do not go together to 2."""
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if getattr(args, "verbose", False) else logging.INFO,
        format="%(asctime)s %(name)s: %(message)s",
        datefmt="%H:%M:%S",
    )
    try:
        return runner(args)
    except UsageError as err:
        print(f"{parser.prog}: error: {err}", file=sys.stderr)
        return 2
    except FusionlocError as err:
        print(f"{parser.prog}: error: {err}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(f"{parser.prog}: interrupted", file=sys.stderr)
        return 130


def _int_at_least(text: str, minimum: int) -> int:
    try:
        value = int(text)
    except ValueError as err:
        raise argparse.ArgumentTypeError(f"expected an integer >= {minimum}, got {text!r}") from err
    if value < minimum:
        raise argparse.ArgumentTypeError(f"expected an integer >= {minimum}, got {text!r}")
    return value


def positive_int(text: str) -> int:
    """argparse type: an integer > 0."""
    return _int_at_least(text, 1)


def non_negative_int(text: str) -> int:
    """argparse type: an integer >= 0."""
    return _int_at_least(text, 0)


def positive_float(text: str) -> float:
    """argparse type: a finite float > 0."""
    try:
        value = float(text)
    except ValueError as err:
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text!r}") from err
    if not value > 0 or value == float("inf"):
        raise argparse.ArgumentTypeError(f"expected a positive finite number, got {text!r}")
    return value


def size_wxh(text: str) -> tuple[int, int]:
    """argparse type: ``WxH`` with both sides > 0, e.g. ``1280x720``."""
    parts = text.lower().split("x")
    try:
        width, height = (int(p) for p in parts)
    except ValueError as err:
        raise argparse.ArgumentTypeError(f"expected WxH such as 1280x720, got {text!r}") from err
    if width <= 0 or height <= 0:
        raise argparse.ArgumentTypeError(f"expected positive WxH, got {text!r}")
    return width, height


def add_verbose(parser: argparse.ArgumentParser) -> None:
    """Add the common ``-v/--verbose`` flag."""
    parser.add_argument("-v", "--verbose", action="store_true", help="log debug messages")
