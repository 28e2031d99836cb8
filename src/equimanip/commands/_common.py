"""What the commands share: passing their arguments on by name, and their one-line notes."""

from __future__ import annotations

import sys
from typing import Any

__all__ = ["note", "pick"]


def pick(args: Any, *names: str) -> dict[str, Any]:
    """``{name: args.name}`` for each name: the arguments a command passes on as they are."""
    return {name: getattr(args, name) for name in names}


def note(command: str, text: str) -> None:
    """``<command>: <text>`` on stderr (stdout is the command's output: tables, JSON)."""
    print(f"{command}: {text}", file=sys.stderr)
