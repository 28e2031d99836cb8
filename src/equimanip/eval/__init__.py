"""equimanip.eval: one rollout evaluator for every policy; tables, charts, GIFs.

Example::

    from equimanip.eval import evaluate
    res = evaluate("runs/dp3", "pick_place", settings=("canonical", "se3"), episodes=20,
                   workers=2, out_dir="runs/dp3/eval")
    res["settings"]["se3"]["success_rate"], res["settings"]["se3"]["ci_low"]

Evaluation seeds start at ``EVAL_SEED_OFFSET`` (10 000); demonstrations use seeds from 0.
A worker that dies, raises or times out stops the evaluation with ``EvaluationError`` (its
``results``: the episodes that finished, marked partial).
"""

from ._errors import EvaluationError
from ._evaluate import (
    EVAL_SEED_OFFSET,
    controller_for,
    env_kwargs_for,
    evaluate,
    load_for_eval,
    read_run_info,
    rollout,
)
from ._report import markdown_table, plot_success, write_report
from ._stats import Z95, wilson_interval

__all__ = [
    "EVAL_SEED_OFFSET",
    "EvaluationError",
    "Z95",
    "controller_for",
    "env_kwargs_for",
    "evaluate",
    "load_for_eval",
    "markdown_table",
    "plot_success",
    "read_run_info",
    "rollout",
    "wilson_interval",
    "write_report",
]
