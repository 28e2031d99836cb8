"""``equimanip demo``: the project's point in about 15 minutes on 2 CPU cores.

1. collect ``demos`` canonical demonstrations of ``task`` with the scripted expert
   (``<out>/demos.zarr``);
2. train every policy of ``policies`` (default dp3 and EquiBot) on those same demonstrations, side
   by side in child processes (``equimanip train``, one torch thread each, at most ``jobs`` at a
   time), each for a fixed number of STEPS (``--dp3-steps``, ``--equibot-steps``, ...): a busy
   machine takes longer but trains the same (``<out>/<policy>``; an interrupted run resumes;
   its output in ``<out>/logs/train_<policy>.log``);
3. evaluate each in ``settings`` (default canonical and se3) on seeds disjoint from the
   demonstrations' (``<out>/eval/<policy>``: results.json, results.md, success_rate.png);
4. record one ``gif_setting`` episode of each (``<out>/<policy>_se3.gif``), all from the same
   seed: the first evaluation seed of that setting that the most policies solved (``--gif-seed``
   picks one), so that the GIFs show one scene that the equivariant policy solves and the
   baseline does not;
5. print the side-by-side table (rows: policies, columns: settings) and write it to
   ``<out>/results.md``.

The estimate printed at the start comes from the speeds below; a second one, from the speeds
the trainings measure, follows once each has logged a few dozen steps, then one a minute.

Each step is skipped when its output exists and is up to date: the store through collect's
``--resume`` (a store a killed demo left half-collected is finished); a run whose newest
checkpoint reached its steps and whose policy was exported after it (fewer steps: resumed,
``--steps`` extends it); an evaluation or GIF whose record in ``<out>/.stamps`` names the same
request and the same exported policy. ``--force`` removes the store and the selected policies'
outputs first.

Default steps and batch (2026-12-17): ``make demo`` with dp3 at 3,000 steps and EquiBot at 1,500,
batch 32, alone on the idle 2-core machine, took 20.3 min (docs/results.md): the trainings ran
side by side at 3.0 (dp3) and 1.6 (EquiBot) steps/s and took 16.5 min. At batch 16 a step costs
0.66x (dp3) and 0.60x (EquiBot) of one at batch 32 (one thread each, measured in one run beside
two other trainings), so dp3 ~4.5 and EquiBot ~2.6 steps/s: EquiBot's 1,700 steps take ~10.9
min, dp3's 3,000 ~11.1 min; collecting takes ~0.3 min, evaluating 2 x 2 x 20 episodes ~2.4
min (measured), the two GIFs ~0.4 min: ~14.5 min (measured alone on the idle machine: 14.1 min,
14.8 with ``equimanip check`` before it; with an evaluation beside it for its first 10 minutes:
17.8; docs/results.md). Batch 16 because, at a fixed budget of
minutes, twice the updates taught E3Flow more than twice the batch did (15% at 997 steps of
batch 32, 72% at 1,987 of batch 16, docs/e3flow.md). dp3 is the non-equivariant baseline that
does nothing once the scene moves. E3Flow and SDP (``--policies e3flow,sdp``) use the speeds the
Makefile's repro-e3flow runs logged at batch 16 (1.10 / 1.28 steps/s side by side).
"""

from __future__ import annotations

import json
import shutil
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ._train_jobs import DemoError, TrainJob, makespan, run_jobs

__all__ = ["RECIPES", "Args", "DemoError", "Recipe", "main", "side_by_side_table"]


@dataclass(frozen=True)
class Recipe:
    """How the demo trains and times one policy: the Makefile's RECIPE (cpu preset, warm-up 200)
    at the demo's batch, plus the policy's own ``lr`` and ``flags``; ``steps_per_s``: its
    training speed at batch ``BATCH_OF_SPEEDS`` (one thread, beside another training, idle 2-core
    machine); ``episode_s``: seconds per evaluation episode (one thread)."""

    lr: float
    steps_per_s: float
    episode_s: float
    flags: tuple[str, ...] = ()


# a policy is in the demo when it has a recipe here and a ``<name>_steps`` field in Args
RECIPES: dict[str, Recipe] = {
    "dp3": Recipe(lr=3e-4, steps_per_s=4.5, episode_s=3.0),
    "equibot": Recipe(lr=1e-3, steps_per_s=2.6, episode_s=3.0),
    "e3flow": Recipe(lr=1e-3, steps_per_s=1.1, episode_s=6.0),
    "sdp": Recipe(
        lr=1e-3,
        steps_per_s=1.28,
        episode_s=4.0,
        flags=("--set", "scheduler.num_inference_steps=10"),  # DDPM in 10 strided steps
    ),
}
WARMUP = 200
BATCH_OF_SPEEDS = 16
# a step at batch b costs ~(b / 16) ** 0.7 of one at 16 (batch 32: 1.5x dp3, 1.66x EquiBot)
BATCH_COST_EXPONENT = 0.7
CKPT_EVERY = 200
LOG_EVERY = 20
# seconds, idle machine: collect start-up and per demonstration, evaluation start-up (workers
# spawn and load), one GIF's rendering beyond its episode (~120 frames at ~50 ms)
COLLECT_START_S, COLLECT_DEMO_S = 6.0, 1.5
EVAL_START_S = 12.0
GIF_RENDER_S = 6.0


@dataclass(kw_only=True)
class Args:
    """Collect -> train the policies side by side for fixed steps -> evaluate -> GIFs -> table
    (each step skipped when its output is up to date).

    Example: equimanip demo  (dp3 and EquiBot on pick_place, ~15 min on 2 cores, runs/demo)

    Example: equimanip demo --policies dp3,equibot,e3flow --task open_drawer --out runs/demo_od
    """

    out: Path = Path("runs/demo")  # demo directory
    task: str = "pick_place"  # built-in task
    demos: int = 10  # canonical demonstrations to collect
    n_points: int = 256  # point-cloud size (cropped above the table)
    policies: str = "dp3,equibot"  # trained side by side (of dp3, equibot, e3flow, sdp)
    dp3_steps: int = 3000  # dp3's training steps
    equibot_steps: int = 1700  # EquiBot's training steps
    e3flow_steps: int = 700  # E3Flow's training steps
    sdp_steps: int = 850  # SDP's training steps
    batch_size: int = 16  # training batch
    preset: str = "cpu"  # policy sizes (cpu; tiny for tests)
    jobs: int = 2  # trainings at a time (one core and one torch thread each)
    settings: str = "canonical,se3"  # comma-separated evaluation settings
    episodes: int = 20  # evaluation episodes per setting
    workers: int = 2  # evaluation processes
    max_steps: int | None = None  # cap on each evaluated / recorded episode (default: the task's)
    gifs: bool = True  # record one episode of each policy in gif_setting
    gif_setting: str = "se3"  # the GIFs' setting
    gif_seed: int | None = None  # the GIFs' seed (default: the first the most policies solved)
    seed: int = 0  # training seed
    force: bool = False  # redo every step
    progress: bool = True  # progress bars (collect, evaluate)
    minutes: float | None = None  # removed: the demo trains fixed steps (refused when given)

    def __post_init__(self) -> None:
        self.out = Path(self.out)
        if self.minutes is not None:
            raise ValueError(
                f"minutes={self.minutes}: the demo trains a fixed number of steps (so a busy "
                "machine trains the same, only slower); set --dp3-steps / --equibot-steps"
            )
        for name, low in _INT_MIN:
            if getattr(self, name) < low:
                raise ValueError(f"{name}={getattr(self, name)} must be >= {low}")
        for name in RECIPES:
            if getattr(self, f"{name}_steps") < 1:
                raise ValueError(f"{name}_steps={getattr(self, f'{name}_steps')} must be >= 1")
        if self.gif_seed is not None and self.gif_seed < 0:
            raise ValueError(f"gif_seed={self.gif_seed} must be >= 0 (or unset: chosen)")
        if self.max_steps is not None and self.max_steps < 1:
            raise ValueError(f"max_steps={self.max_steps} must be >= 1 (or unset: the task's)")
        self.policy_names = _parse_list("policies", self.policies, tuple(RECIPES))
        from equimanip.envs import SETTINGS, TASKS
        from equimanip.policies import preset_names

        self.setting_names = _parse_list("settings", self.settings, SETTINGS)
        if self.gif_setting not in SETTINGS:
            raise ValueError(f"gif_setting={self.gif_setting!r} must be one of {SETTINGS}")
        if self.task not in TASKS:
            raise ValueError(f"task={self.task!r} must be one of {sorted(TASKS)}")
        presets = sorted(set.intersection(*(set(preset_names(p)) for p in self.policy_names)))
        if self.preset not in presets:
            raise ValueError(f"preset={self.preset!r} must be one of {presets}")
        if self.out.exists() and not self.out.is_dir():
            raise ValueError(f"out={str(self.out)!r} is a file, not a directory")

    def steps_of(self, policy: str) -> int:
        return int(getattr(self, f"{policy}_steps"))

    def steps_per_s(self, policy: str) -> float:
        """The expected training speed of ``policy`` at this batch."""
        ratio = self.batch_size / BATCH_OF_SPEEDS
        return RECIPES[policy].steps_per_s / ratio**BATCH_COST_EXPONENT


_INT_MIN = (
    ("demos", 1),
    ("n_points", 1),
    ("batch_size", 1),
    ("jobs", 1),
    ("episodes", 1),
    ("workers", 1),
    ("seed", 0),
)


def _parse_list(field: str, text: str, allowed: tuple[str, ...]) -> tuple[str, ...]:
    """Comma-separated names, each in ``allowed``, none twice; ValueError naming the field."""
    names = tuple(s.strip() for s in text.split(",") if s.strip())
    if not names:
        raise ValueError(f"{field}={text!r} names none of {allowed}")
    bad = [n for n in names if n not in allowed]
    if bad:
        raise ValueError(f"{field}={text!r}: {bad} not among {allowed}")
    if len(set(names)) != len(names):
        raise ValueError(f"{field}={text!r} names one twice")
    return names


def _say(msg: str) -> None:
    print(f"[demo] {msg}", file=sys.stderr, flush=True)


def _min(seconds: float) -> str:
    return f"{seconds / 60:.1f} min"


# ------------------------------------------------------------------------------ where things are
@dataclass(frozen=True)
class _Paths:
    out: Path

    @property
    def demos(self) -> Path:
        return self.out / "demos.zarr"

    def run(self, policy: str) -> Path:
        return self.out / policy

    def eval(self, policy: str) -> Path:
        return self.out / "eval" / policy

    def gif(self, policy: str, setting: str) -> Path:
        return self.out / f"{policy}_{setting}.gif"

    def log(self, policy: str) -> Path:
        return self.out / "logs" / f"train_{policy}.log"

    def stamp(self, kind: str, policy: str) -> Path:
        return self.out / ".stamps" / f"{kind}_{policy}.json"

    @property
    def table(self) -> Path:
        return self.out / "results.md"


def remove_outputs(paths: _Paths, policies: tuple[str, ...], gif_setting: str) -> None:
    """``--force``: remove the store and these policies' runs, evaluations, GIFs, stamps and
    logs (only those paths: other files in ``out`` stay)."""
    doomed = [paths.demos, paths.table]
    for p in policies:
        doomed += [paths.run(p), paths.eval(p), paths.gif(p, gif_setting), paths.log(p)]
        doomed += [paths.stamp("eval", p), paths.stamp("gif", p)]
    for path in doomed:
        if path.is_dir():
            shutil.rmtree(path)
        else:
            path.unlink(missing_ok=True)


# ------------------------------------------------------------------------ is a step up to date?
def trained_steps(run: Path) -> int:
    """The step of the run's newest complete checkpoint (0 without one)."""
    from equimanip.train import list_checkpoints

    found = list_checkpoints(run)
    return found[-1][0] if found else 0


def training_done(run: Path, steps: int) -> bool:
    """The run reached ``steps`` and its policy was exported after its newest checkpoint (a
    run killed between the two resumes, and exports)."""
    from equimanip.train import list_checkpoints

    found = list_checkpoints(run)
    policy = run / "policy" / "config.json"
    if not found or not policy.is_file():
        return False
    step, ckpt = found[-1]
    return step >= steps and policy.stat().st_mtime_ns >= (ckpt / "state.json").stat().st_mtime_ns


def policy_identity(run: Path) -> str | None:
    """Which export of the run's policy this is (weights' size and modification time)."""
    weights = run / "policy" / "model.safetensors"
    try:
        st = weights.stat()
    except FileNotFoundError:
        return None
    return f"{st.st_size}:{st.st_mtime_ns}"


def stamp_matches(stamp: Path, request: dict[str, Any]) -> bool:
    """The step recorded in ``stamp`` was made from exactly ``request``."""
    try:
        return json.loads(stamp.read_text()) == request
    except (FileNotFoundError, json.JSONDecodeError):
        return False


def write_stamp(stamp: Path, request: dict[str, Any]) -> None:
    from equimanip.io import write_text_atomic

    stamp.parent.mkdir(parents=True, exist_ok=True)
    write_text_atomic(stamp, json.dumps(request, sort_keys=True))


def _eval_request(args: Args, paths: _Paths, policy: str) -> dict[str, Any]:
    from equimanip.eval import EVAL_SEED_OFFSET

    return {
        "task": args.task,
        "settings": list(args.setting_names),
        "episodes": args.episodes,
        "max_steps": args.max_steps,
        "seed_offset": EVAL_SEED_OFFSET,
        "policy": policy_identity(paths.run(policy)),
    }


def choose_gif_seed(
    results: dict[str, dict[str, Any] | None], setting: str, fallback: int
) -> tuple[int, int]:
    """``(seed, policies that solved it)``: the first seed of ``setting`` that the most of the
    policies' evaluations (``evaluate()`` results by policy, None where missing) solved;
    ``(fallback, 0)`` where none was solved or none has per-episode results."""
    solved: dict[int, int] = {}
    for res in results.values():
        for ep in ((res or {}).get("settings", {}).get(setting) or {}).get("results", []):
            solved[int(ep["seed"])] = solved.get(int(ep["seed"]), 0) + bool(ep["success"])
    if not solved or max(solved.values()) == 0:
        return fallback, 0
    best = max(solved.values())
    return min(seed for seed, k in solved.items() if k == best), best


def _eval_results(args: Args, paths: _Paths) -> dict[str, dict[str, Any] | None]:
    out: dict[str, dict[str, Any] | None] = {}
    for p in args.policy_names:
        f = paths.eval(p) / "results.json"
        out[p] = json.loads(f.read_text()) if f.is_file() else None
    return out


def gif_choice(args: Args, results: dict[str, dict[str, Any] | None]) -> tuple[int, str]:
    """``(seed, why)`` of the GIFs: ``--gif-seed``, else the first ``gif_setting`` seed that the
    most policies solved in ``results`` (``_eval_results``), else the evaluation's first."""
    from equimanip.eval import EVAL_SEED_OFFSET

    if args.gif_seed is not None:
        return args.gif_seed, "chosen by --gif-seed"
    seed, solved = choose_gif_seed(results, args.gif_setting, EVAL_SEED_OFFSET)
    if not solved:
        return seed, "the first: no policy solved one"
    return seed, f"the first that {solved} of the {len(args.policy_names)} policies solved"


def _gif_request(args: Args, paths: _Paths, policy: str, seed: int) -> dict[str, Any]:
    return {
        "task": args.task,
        "setting": args.gif_setting,
        "seed": seed,
        "max_steps": args.max_steps,
        "policy": policy_identity(paths.run(policy)),
    }


def eval_done(args: Args, paths: _Paths, policy: str) -> bool:
    results = paths.eval(policy) / "results.json"  # a partial evaluation goes elsewhere
    request = _eval_request(args, paths, policy)
    return results.is_file() and stamp_matches(paths.stamp("eval", policy), request)


def gif_done(args: Args, paths: _Paths, policy: str, seed: int) -> bool:
    request = _gif_request(args, paths, policy, seed)
    gif = paths.gif(policy, args.gif_setting)
    return gif.is_file() and stamp_matches(paths.stamp("gif", policy), request)


# --------------------------------------------------------------------------------- the steps
def _store_keys(args: Args) -> dict[str, bool]:
    """The optional store keys the selected policies observe (e3flow: the wrist camera)."""
    from equimanip.commands.train import build_policy_config

    keys: set[str] = set()
    for name in args.policy_names:
        keys |= set(build_policy_config(name, args.preset).obs_keys)
    return {"wrist_rgb": "wrist_rgb" in keys, "point_rgb": "point_rgb" in keys}


def _collect(args: Args, paths: _Paths) -> None:
    from equimanip.commands import collect

    # always through resume: a complete store is kept as it is, and one a killed demo left
    # half-collected is finished (a store that merely exists may hold fewer demonstrations)
    rc = collect.main(
        collect.Args(
            task=args.task,
            setting="canonical",
            episodes=args.demos,
            out=paths.demos,
            n_points=args.n_points,
            table_points=False,  # objects + gripper: what the policies learn from fastest here
            progress=args.progress,
            resume=True,
            seed=0,
            **_store_keys(args),
        )
    )
    if rc != 0:
        raise DemoError(
            f"collect kept fewer than demos={args.demos} successful {args.task} episodes "
            f"in {str(paths.demos)!r}"
        )


def train_command(args: Args, paths: _Paths, policy: str, resume: bool) -> list[str]:
    """``equimanip train`` argv of ``policy``'s run (the Makefile's RECIPE, no compilation:
    it costs minutes of the demo's budget)."""
    recipe = RECIPES[policy]
    cmd = [
        sys.executable,
        "-m",
        "equimanip",
        "train",
        "--policy",
        policy,
        "--data",
        str(paths.demos),
        "--out",
        str(paths.run(policy)),
        "--steps",
        str(args.steps_of(policy)),
        "--preset",
        args.preset,
        "--batch-size",
        str(args.batch_size),
        "--warmup",
        str(WARMUP),
        "--lr",
        repr(recipe.lr),
        "--seed",
        str(args.seed),
        "--device",
        "cpu",
        "--ckpt-every",
        str(CKPT_EVERY),
        "--log-every",
        str(LOG_EVERY),
        "--no-progress",
        *recipe.flags,
    ]
    return cmd + (["--resume"] if resume else [])


def _train_jobs(args: Args, paths: _Paths) -> list[TrainJob]:
    jobs = []
    for p in args.policy_names:
        run, steps = paths.run(p), args.steps_of(p)
        if training_done(run, steps):
            continue
        start = trained_steps(run)
        jobs.append(
            TrainJob(
                name=p,
                cmd=train_command(args, paths, p, resume=start > 0),
                run=run,
                log=paths.log(p),
                steps=steps,
                start_step=start,
                steps_per_s=round(args.steps_per_s(p), 2),
                env={"OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"},  # one core each
            )
        )
    return jobs


def _eval_seconds(args: Args, policy: str) -> float:
    episodes = args.episodes * len(args.setting_names)
    return EVAL_START_S + RECIPES[policy].episode_s * episodes / args.workers


def _gif_seconds(policy: str) -> float:
    return RECIPES[policy].episode_s + GIF_RENDER_S


def _plan(args: Args, paths: _Paths, jobs: list[TrainJob]) -> tuple[str, float]:
    """What is left to do, said in one line with its estimated time on an idle machine, and
    the estimated seconds of the work after the training (evaluations, GIFs)."""
    retrain = {j.name for j in jobs}
    evals = [p for p in args.policy_names if p in retrain or not eval_done(args, paths, p)]
    seed = gif_choice(args, _eval_results(args, paths))[0]  # as the results on disk choose it
    gifs = [p for p in args.policy_names if p in retrain or not gif_done(args, paths, p, seed)]
    gifs = gifs if args.gifs else []
    eval_s = sum(_eval_seconds(args, p) for p in evals)
    gif_s = sum(_gif_seconds(p) for p in gifs)
    collect_s = 0.0 if paths.demos.exists() else COLLECT_START_S + COLLECT_DEMO_S * args.demos
    each = [(j.steps - j.start_step) / j.steps_per_s for j in jobs]
    train_s = makespan(each, args.jobs)
    parts = []
    if collect_s:
        parts.append(f"collect {args.demos} demonstrations (~{_min(collect_s)})")
    if jobs:
        said = ", ".join(
            f"{j.name} to {j.steps:,} steps (~{_min(s)} at ~{j.steps_per_s:g} steps/s)"
            for j, s in zip(jobs, each)
        )
        parts.append(f"train {said}{_side_by_side(args, jobs)} (~{_min(train_s)})")
    if evals:
        parts.append(
            f"evaluate {', '.join(evals)} in {', '.join(args.setting_names)} x "
            f"{args.episodes} episodes (~{_min(eval_s)})"
        )
    if gifs:
        parts.append(f"GIFs of {', '.join(gifs)} (~{_min(gif_s)})")
    total = collect_s + train_s + eval_s + gif_s
    line = "; ".join(parts) if parts else "nothing left to do"
    return f"{line}: ~{_min(total)} in all on an idle 2-core machine", eval_s + gif_s


def _side_by_side(args: Args, jobs: list[TrainJob]) -> str:
    return f", {min(args.jobs, len(jobs))} at a time" if len(jobs) > 1 else ""


def _evaluate(args: Args, paths: _Paths, policy: str) -> None:
    from equimanip.eval import evaluate

    res = evaluate(
        paths.run(policy),
        args.task,
        settings=args.setting_names,
        episodes=args.episodes,
        workers=args.workers,
        out_dir=paths.eval(policy),
        max_steps=args.max_steps,
        progress=args.progress,
    )
    write_stamp(paths.stamp("eval", policy), _eval_request(args, paths, policy))
    rates = ", ".join(f"{s} {r['successes']}/{r['episodes']}" for s, r in res["settings"].items())
    _say(f"3/4 evaluate {policy}: {rates} ({res['seconds']:.0f} s)")


def record_gif(
    run: Path,
    task: str,
    setting: str,
    seed: int,
    out: Path,
    *,
    max_steps: int | None = None,
    label: str | None = None,
) -> bool:
    """One episode of the run's policy in ``setting`` from seed ``seed`` (the evaluator's
    controller and seeding, one torch thread as in its workers) -> the GIF ``out``; success."""
    import torch

    from equimanip.envs import make
    from equimanip.envs.render import record_rollout, save_gif
    from equimanip.eval import controller_for, env_kwargs_for, load_for_eval

    policy, info = load_for_eval(run)
    env = make(task, setting=setting, seed=seed, **env_kwargs_for(policy, info))
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        ctrl = controller_for(policy, seed)
        ctrl.reset()
        frames, ok = record_rollout(env, seed, ctrl.act, max_steps=max_steps, label=label)
    finally:
        torch.set_num_threads(threads)
        env.close()
    save_gif(frames, out)
    return ok


def _gif(args: Args, paths: _Paths, policy: str, seed: int) -> None:
    out = paths.gif(policy, args.gif_setting)
    ok = record_gif(
        paths.run(policy),
        args.task,
        args.gif_setting,
        seed,
        out,
        max_steps=args.max_steps,
        label=f"{policy} ({trained_steps(paths.run(policy)):,} steps)",
    )
    write_stamp(paths.stamp("gif", policy), _gif_request(args, paths, policy, seed))
    _say(
        f"4/4 GIF {policy}: {args.gif_setting} seed {seed}, "
        f"{'success' if ok else 'no success'} -> {out}"
    )


# --------------------------------------------------------------------------------- the table
def _cell(row: dict[str, Any] | None) -> str:
    if not row or not row.get("episodes"):
        return "–"
    k, n = int(row["successes"]), int(row["episodes"])
    return f"{k}/{n} ({100 * k / n:.0f}%)"


def side_by_side_table(
    rows: list[tuple[str, int, dict[str, Any] | None]], settings: tuple[str, ...]
) -> str:
    """Markdown table: one row per ``(policy, steps trained, evaluate() results or None)``,
    one column per setting with ``successes/episodes (rate%)`` (– where none finished)."""
    lines = [
        "| policy | steps | " + " | ".join(settings) + " |",
        "|---|---:|" + "---:|" * len(settings),
    ]
    for name, steps, res in rows:
        per = (res or {}).get("settings", {})
        partial = " (partial)" if res and res.get("partial") else ""
        cells = " | ".join(_cell(per.get(s)) for s in settings)
        lines.append(f"| {name}{partial} | {steps:,} | {cells} |")
    return "\n".join(lines) + "\n"


def _report(
    args: Args, paths: _Paths, results: dict[str, dict[str, Any] | None], seconds: float
) -> str:
    from equimanip.eval import EVAL_SEED_OFFSET

    rows = [(p, trained_steps(paths.run(p)), results[p]) for p in args.policy_names]
    text = [
        f"# equimanip demo: `{args.task}`",
        "",
        f"{args.demos} canonical demonstrations; each policy trained on them (preset "
        f"`{args.preset}`, batch {args.batch_size}, one core each); {args.episodes} evaluation "
        f"episodes per setting (seeds {EVAL_SEED_OFFSET}+, disjoint from the demonstrations'; "
        f"95% Wilson intervals in eval/<policy>/results.md).",
        "",
        side_by_side_table(rows, args.setting_names),
    ]
    gifs = [p for p in args.policy_names if paths.gif(p, args.gif_setting).is_file()]
    if args.gifs and gifs:
        seed, how = gif_choice(args, results)
        text.append(
            f"One `{args.gif_setting}` episode of each, the same scene (seed {seed}, {how}): "
            + ", ".join(f"[{p}]({paths.gif(p, args.gif_setting).name})" for p in gifs)
            + "\n"
        )
    text.append(
        f"`equimanip demo` took {seconds / 60:.1f} min this time (up-to-date steps skipped).\n"
    )
    return "\n".join(text)


# ---------------------------------------------------------------------------------- main
def main(args: Args) -> int:
    """Run the pipeline; returns 0. A step that fails raises (DemoError, EvaluationError,
    ValueError) naming the step; the steps done before it are kept and skipped by a rerun."""
    from equimanip.io import write_text_atomic

    t0 = time.perf_counter()
    paths = _Paths(args.out)
    if args.force:
        remove_outputs(paths, args.policy_names, args.gif_setting)
    args.out.mkdir(parents=True, exist_ok=True)

    jobs = _train_jobs(args, paths)
    plan, tail_s = _plan(args, paths, jobs)
    _say(f"plan: {plan} (the steps are fixed: a busy machine takes longer and trains the same)")

    _say(f"1/4 collect: {args.demos} canonical {args.task} demonstrations -> {paths.demos}")
    _collect(args, paths)

    for p in args.policy_names:
        if p not in {j.name for j in jobs}:
            _say(
                f"2/4 train {p}: {paths.run(p)} has {trained_steps(paths.run(p)):,} steps "
                f"(>= {args.steps_of(p):,}), skipped"
            )
    if jobs:
        _say(f"2/4 train: {', '.join(j.name for j in jobs)}{_side_by_side(args, jobs)}")
        run_jobs(jobs, slots=args.jobs, say=_say, tail_s=tail_s)

    for p in args.policy_names:
        if eval_done(args, paths, p):
            _say(f"3/4 evaluate {p}: {paths.eval(p) / 'results.json'} is up to date, skipped")
        else:
            _evaluate(args, paths, p)

    results = _eval_results(args, paths)  # read once: the GIFs' seed and the table
    if args.gifs:
        seed = gif_choice(args, results)[0]
        for p in args.policy_names:
            if gif_done(args, paths, p, seed):
                _say(f"4/4 GIF {p}: {paths.gif(p, args.gif_setting)} is up to date, skipped")
            else:
                _gif(args, paths, p, seed)

    report = _report(args, paths, results, time.perf_counter() - t0)
    write_text_atomic(paths.table, report)
    print(report)
    _say(f"done in {_min(time.perf_counter() - t0)}; table: {paths.table}")
    return 0


if __name__ == "__main__":
    import tyro

    raise SystemExit(main(tyro.cli(Args)))
