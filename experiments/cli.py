"""Argument types shared by the command lines of the studies."""

from __future__ import annotations

import argparse
from collections.abc import Callable

__all__ = ["int_at_least"]


def int_at_least(name: str, minimum: int = 1) -> Callable[[str], int]:
    """An ``argparse`` type: an integer of at least ``minimum``, with an error naming ``name``
    (e.g. ``"--episodes"``)."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name} must be an integer, got {text!r}") from None
        if value < minimum:
            raise argparse.ArgumentTypeError(f"{name} must be >= {minimum}, got {value}")
        return value

    return parse
