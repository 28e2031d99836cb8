"""The evaluator's error: an evaluation that stopped before its last episode."""

from __future__ import annotations

from typing import Any

__all__ = ["EvaluationError"]


class EvaluationError(RuntimeError):
    """An episode failed (its worker died, timed out or raised) and the evaluation stopped.

    ``episode``: ``{"task", "setting", "seed", "reason"}`` of the episode that failed;
    ``results``: what finished, as ``evaluate`` returns it, marked ``"partial": True`` (and
    written to ``results.partial.*`` when the evaluation had an ``out_dir``).
    """

    def __init__(self, message: str, *, episode: dict[str, Any], results: dict[str, Any]) -> None:
        super().__init__(message)
        self.episode, self.results = episode, results
