"""What the commands share: passing their arguments on by name, and their one-line notes."""

from __future__ import annotations

import sys
from typing import Any

__all__ = ["at_least", "in_range", "note", "pick"]


def pick(args: Any, *names: str) -> dict[str, Any]:
    """``{name: args.name}`` for each name: the arguments a command passes on as they are."""
    return {name: getattr(args, name) for name in names}


def at_least(args: Any, low: float, *names: str, note: str = "", strict: bool = False) -> None:
    """ValueError ``name=value must be >= low`` (``> low`` when ``strict``; `` (note)`` after
    it) for the first argument among ``names`` below ``low``; an unset (None) one passes."""
    for name in names:
        v = getattr(args, name)
        if v is not None and not (v > low if strict else v >= low):
            extra = f" ({note})" if note else ""
            raise ValueError(f"{name}={v!r} must be {'>' if strict else '>='} {low}{extra}")


def in_range(args: Any, name: str, low: float, high: float, note: str = "") -> None:
    """ValueError ``name=value must be in [low, high]`` unless it is."""
    v = getattr(args, name)
    if not low <= v <= high:
        raise ValueError(f"{name}={v!r} must be in [{low}, {high}]{f' ({note})' if note else ''}")


def note(command: str, text: str) -> None:
    """``<command>: <text>`` on stderr (stdout is the command's output: tables, JSON)."""
    print(f"{command}: {text}", file=sys.stderr)
