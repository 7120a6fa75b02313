"""The argument types of the `omote` command (argparse ``type=``): each turns one command-line word into a value or
raises :class:`argparse.ArgumentTypeError` with a short reason. One place for them: core.cli and the subcommands that
register themselves from other modules (core.batch) use these.
"""

from __future__ import annotations

import argparse


def shown(text: str) -> str:
    """`text` quoted for an error line, cut to 40 characters (a 5000-digit argument is not repeated whole)."""
    return repr(text) if len(text) <= 40 else f"{text[:30]!r}... ({len(text)} characters)"


def components(text: str) -> int | float:
    """--components: a whole number, or a variance fraction such as 0.95."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {shown(text)}") from None
    if value.is_integer() and value >= 1:
        return int(value)
    if 0 < value < 1:
        return value
    raise argparse.ArgumentTypeError(f"must be a whole number >= 1 or a fraction in (0, 1), got {text}")


def positive_int(text: str) -> int:
    """A whole number >= 1 (a count: workers, subjects, neighbours)."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a whole number: {shown(text)}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {value}")
    return value


def seed(text: str) -> int:
    """--seed: a whole number >= 0 (numpy's generators take no negative seed)."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a whole number: {shown(text)}") from None
    if not 0 <= value < 2**128:
        raise argparse.ArgumentTypeError(f"must be a whole number >= 0 (and < 2**128), got {shown(text)}")
    return value


def weights(text: str):
    """--weights: paper, uniform, inverse-distance, or a comma-separated list of numbers."""
    if text in ("paper", "uniform", "inverse-distance"):
        return text
    try:
        return [float(w) for w in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"weights must be paper, uniform, inverse-distance or a comma-separated list of numbers, got {text!r}"
        ) from None


def fraction(text: str) -> float:
    """A number in [0, 1]."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {shown(text)}") from None
    if not 0.0 <= value <= 1.0:
        raise argparse.ArgumentTypeError(f"must lie in [0, 1], got {text}")
    return value


def int_list(text: str) -> list[int]:
    """Comma-separated whole numbers >= 1, such as 5,10,20."""
    try:
        values = [int(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated whole numbers, got {text!r}") from None
    if not values or min(values) < 1:
        raise argparse.ArgumentTypeError(f"expected whole numbers >= 1, got {text!r}")
    return values
