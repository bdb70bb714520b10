"""Errors a user can cause. The command line turns these into one-line messages (exit status 2)."""
from __future__ import annotations

from pathlib import Path


class HhcalError(ValueError):
    """Base of every user-facing error in hhcal (bad file, bad argument, no convergence)."""


def read_text(path, what: str, error: type = HhcalError) -> str:
    """The text of a user's file, or `error` with one line: '<path>: no such <what>'."""
    path = Path(path)
    try:
        return path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise error(f"{path}: no such {what}") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise error(f"{path}: cannot read ({exc})") from None
