"""``equimanip view STORE``: a store's episode in 3-D in the browser, or a static export.

    equimanip view demos.zarr --episode 3                 # http://127.0.0.1:8080, this machine
    equimanip view demos.zarr --run runs/dp3 --step 20    # the run's chunks beside the demo
    equimanip view demos.zarr --export episode0.png       # 4 steps side by side (matplotlib)
    equimanip view demos.zarr --run runs/dp3 --export episode0.html --steps 0 10 20

See docs/view.md. The page is served by viser from its own package (no network needed); it
binds to 127.0.0.1 unless ``--host`` says otherwise and has no access control.
"""

from __future__ import annotations

import contextlib
import io
import signal
import sys
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated

import tyro

from ._common import at_least, in_range

__all__ = ["Args", "main"]

_LOCAL_HOSTS = ("127.0.0.1", "localhost", "::1")
_SUFFIXES = (".png", ".html", ".htm")


@dataclass(kw_only=True)
class Args:
    """Show a store's episode in 3-D in the browser (viser), or export it as PNG / HTML.

    Example: equimanip view demos.zarr --episode 0  (then open http://127.0.0.1:8080)

    Example: equimanip view demos.zarr --run runs/dp3 --export report.png

    Draws the point cloud of each step (coloured by point_rgb when the store has it, else by
    height), the gripper pose, the demonstrated actions and, with --run, the run's predicted
    chunks (or EquAct keyframes), computed when the step slider first reaches a step.
    """

    store: tyro.conf.Positional[Annotated[Path, tyro.conf.arg(metavar="STORE")]]  # zarr store
    run: Path | None = None  # a training run (its policy/) or a saved policy directory
    episode: int = 0  # the episode to show
    step: int = 0  # the step shown first
    host: str = "127.0.0.1"  # interface to listen on (0.0.0.0: every interface, no access control)
    port: int = 8080  # 0 picks a free port; a taken port moves on to the next free one
    export: Path | None = None  # write out.png or out.html instead of serving
    steps: tuple[int, ...] = ()  # exported steps (default: 4 evenly spaced in a PNG, all in HTML)
    point_size: float | None = None  # point diameter in metres (default: 2% of the scene's size)
    seed: int = 0  # sampling noise of the predictions (step t uses seed + t)

    def __post_init__(self) -> None:
        self.store = Path(self.store)
        at_least(self, 0, "episode", "step")
        in_range(self, "port", 0, 65535, "0: a free port")
        if self.point_size is not None and not self.point_size > 0:
            raise ValueError(f"point_size={self.point_size} must be > 0 (metres)")
        if self.export is not None and Path(self.export).suffix.lower() not in _SUFFIXES:
            raise ValueError(f"export={str(self.export)!r} must end in one of {list(_SUFFIXES)}")
        if self.steps and self.export is None:
            raise ValueError(f"steps={self.steps} is for --export; the viewer has a slider")
        bad = [t for t in self.steps if t < 0]
        if bad:
            raise ValueError(f"steps={self.steps}: step {bad[0]} must be >= 0")


def main(args: Args) -> int:
    """Open the store, then export or serve until Ctrl-C / SIGTERM; returns 0."""
    from equimanip.view import check_step, episode_scene, export_scene, open_view_store

    store = open_view_store(args.store)
    scene = episode_scene(store, args.episode)
    check_step(scene, args.step)
    predictions = None
    if args.run is not None:
        from equimanip.view.predict import RunPredictions

        predictions = RunPredictions(args.run, store, args.episode, seed=args.seed)
        predictions(args.step)  # a policy that does not fit the store fails here, not later
    if args.export is not None:
        out = export_scene(scene, args.export, steps=args.steps or None, predictions=predictions)
        print(f"equimanip view: wrote {str(out)!r} (episode {args.episode})", file=sys.stderr)
        return 0
    return _serve(args, scene, predictions)


def _serve(args: Args, scene, predictions) -> int:
    from equimanip.view.server import EpisodeViewer

    with contextlib.redirect_stdout(io.StringIO()):  # viser's own banner: we print the URL
        viewer = EpisodeViewer(
            scene,
            predictions=predictions,
            host=args.host,
            port=args.port,
            step=args.step,
            point_size=args.point_size,
            label=f"{args.store.name}: episode {args.episode}",
        )
    moved = f" (port {args.port} was taken)" if args.port not in (0, viewer.port) else ""
    print(
        f"equimanip view: episode {args.episode} of {str(args.store)!r} ({scene.n_steps} "
        f"steps) on {viewer.url}{moved}; Ctrl-C stops",
        file=sys.stderr,
        flush=True,
    )
    if args.host not in _LOCAL_HOSTS:
        print(
            f"equimanip view: warning: listening on {args.host}: anyone who can reach this "
            "port sees the scene",
            file=sys.stderr,
        )
    stop = threading.Event()
    previous = signal.signal(signal.SIGTERM, lambda *_: stop.set())
    try:
        while not stop.wait(0.5):  # a timed wait: Ctrl-C is delivered promptly
            pass
    except KeyboardInterrupt:
        pass
    finally:
        signal.signal(signal.SIGTERM, previous)
        with contextlib.redirect_stdout(io.StringIO()):
            viewer.close()
    print("equimanip view: stopped", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main(tyro.cli(Args, prog="equimanip view")))
