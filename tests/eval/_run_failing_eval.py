"""Run ``evaluate`` on FailingLineEnv in a fresh process (the test guards it with a timeout, so
an evaluator that hangs fails the test instead of hanging the suite).

    python _run_failing_eval.py OUT_ROOT HOW:WORKERS[:EPISODE_TIMEOUT] ...

HOW: kill | hang | raise (FailingLineEnv's), or startup (BrokenInWorkerPolicy). For each
scenario, evaluates into OUT_ROOT/HOW and prints one JSON line: the EvaluationError's
message, episode and partial results (or the results of an evaluation that did not fail).
"""

import functools
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))

from _eval_fakes import BrokenInWorkerPolicy, FailingLineEnv, ScriptedPolicy  # noqa: E402

from equimanip.eval import EvaluationError, evaluate  # noqa: E402

if __name__ == "__main__":
    root = Path(sys.argv[1])
    for spec in sys.argv[2:]:
        how, workers, *timeout = spec.split(":")
        doc = {"how": how}
        try:
            policy = BrokenInWorkerPolicy() if how == "startup" else ScriptedPolicy()
            doc["results"] = evaluate(
                policy,
                "line",
                settings=("canonical", "se3"),
                episodes=4,
                workers=int(workers),
                make_env=functools.partial(FailingLineEnv, fail_at=("se3", 10_001), how=how),
                out_dir=root / how,
                episode_timeout=float(timeout[0]) if timeout else None,
                progress=False,
            )
            doc["error"] = None
        except EvaluationError as err:
            doc.update(error=str(err), episode=err.episode, results=err.results)
        print(json.dumps(doc), flush=True)
