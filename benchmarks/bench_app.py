"""Playback speed of the lab without a browser: steps per second with the six filters on.

A lab server runs in-process with a headless websocket client connected (so every scene call
is really serialised and sent). One tab shows world27 with PF (200), MKF (50), mePFRNN, PFRNN,
HeavyGRU and EnsembleGRU (K = 30). Two rates are measured per trajectory:

* ``live``: stepping 1..T where every step runs all six filters (their per-step work) and then
  draws the step (scene batch, numbers, plot): what playback costs the first time through;
* ``replay``: stepping through the recorded history again (drawing only): what scrubbing and
  replays cost.

Neural filters use the best checkpoint trained on the world found under ``--checkpoints`` (or
usable on it, for the world-independent mePFRNN); a kind without one gets an untrained model
(same architecture, same per-step cost).

    .venv/bin/python benchmarks/bench_app.py [--world world27] [--trajectories 3]
"""

from __future__ import annotations

import argparse
import json
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))  # the browser-less client lives with the tests

from lab_client import HeadlessClient, untrained_checkpoint, wait_for  # noqa: E402

from mepfrnn.checkpoint import find_checkpoints  # noqa: E402
from mepfrnn.lab.history import FilterTrack  # noqa: E402
from mepfrnn.lab.server import Lab, LabConfig  # noqa: E402
from mepfrnn.world import get_world  # noqa: E402

NEURAL = ("mepfrnn", "pfrnn", "heavygru", "ensemblegru")
CLASSICAL = {"pf": 200, "mkf": 50}


def prepare_checkpoints(world_name: str, source: Path, target: Path) -> dict[str, str]:
    """One checkpoint per neural kind in ``target``: the best trained one from ``source``
    (copied), else an untrained one. Returns where each came from."""
    world = get_world(world_name)
    found = find_checkpoints(source, world) if source.is_dir() else []
    origin = {}
    for kind in NEURAL:
        mine = [c for c in found if c.kind == kind and c.val_mse_c is not None]
        own = [c for c in mine if c.world_name == world.name]
        mine = own or mine  # validation MSE_c of another world is not comparable
        if mine:
            best = min(mine, key=lambda c: c.val_mse_c)
            shutil.copytree(
                best.path,
                target / f"{kind}-trained",
                ignore=shutil.ignore_patterns("last.pt", "*.log"),
            )
            origin[kind] = f"trained ({best.path})"
        else:
            untrained_checkpoint(target / f"{kind}-untrained", kind, world)
            origin[kind] = "untrained"
    return origin


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--world", default="world27")
    parser.add_argument("--trajectories", type=int, default=3)
    parser.add_argument("--checkpoints", type=Path, default=ROOT / "checkpoints")
    parser.add_argument("--json", action="store_true", help="print one JSON line")
    args = parser.parse_args()
    torch.set_num_threads(1)

    with tempfile.TemporaryDirectory(prefix="bench-app-") as tmp:
        ckpt = Path(tmp) / "checkpoints"
        origin = prepare_checkpoints(args.world, args.checkpoints, ckpt)
        lab = Lab(
            LabConfig(
                port=0,
                checkpoints_dir=ckpt,
                logs_dir=Path(tmp) / "logs",
                default_world=args.world,
                prefetch=False,
            )
        )
        client = HeadlessClient("127.0.0.1", lab.port)
        try:
            assert wait_for(lambda: lab.tabs), "no tab"
            tab = next(iter(lab.tabs.values()))
            assert wait_for(lambda: tab.frames_drawn > 0)
            session = tab.session
            with session.lock:
                for kind in list(session.slots):
                    wanted = kind in CLASSICAL or kind in NEURAL
                    if kind in CLASSICAL:
                        session.configure(kind, particles=CLASSICAL[kind])
                    session.configure(kind, enabled=wanted)
            shown = sorted(session.tracks)
            assert shown == sorted([*CLASSICAL, *NEURAL]), (shown, tab.notices)

            # Time spent inside the filters' own per-step work.
            filter_seconds = 0.0
            original = FilterTrack.advance_to

            def timed(self: FilterTrack, t: int) -> None:
                nonlocal filter_seconds
                start = time.perf_counter()
                original(self, t)
                filter_seconds += time.perf_counter() - start

            FilterTrack.advance_to = timed  # type: ignore[method-assign]
            live, replay, filter_share = [], [], []
            steps = session.steps
            for seed in range(args.trajectories):
                session.new_trajectory(seed)
                filter_seconds = 0.0
                start = time.perf_counter()
                while session.step(+1):
                    pass
                elapsed = time.perf_counter() - start
                live.append((steps - 1) / elapsed)
                filter_share.append(filter_seconds / elapsed)
                session.seek(1)
                start = time.perf_counter()
                while session.step(+1):
                    pass
                replay.append((steps - 1) / (time.perf_counter() - start))
            FilterTrack.advance_to = original  # type: ignore[method-assign]
            time.sleep(0.5)
            result = {
                "world": args.world,
                "filters": [t.label for t in session.tracks.values()],
                "neural_checkpoints": origin,
                "steps_per_trajectory": steps,
                "trajectories": args.trajectories,
                "live_steps_per_s": round(statistics.median(live), 1),
                "replay_steps_per_s": round(statistics.median(replay), 1),
                "filter_time_share": round(statistics.median(filter_share), 2),
                "bytes_sent_to_client": client.bytes_received,
                "torch_threads": torch.get_num_threads(),
            }
        finally:
            client.close()
            lab.stop()
    if args.json:
        print(json.dumps(result))
    else:
        print(f"lab playback on {result['world']}: {', '.join(result['filters'])}")
        print(f"  neural checkpoints: {origin}")
        print(
            f"  live   (filters + scene): {result['live_steps_per_s']:7.1f} steps/s "
            f"(filters {100 * result['filter_time_share']:.0f}% of the time)"
        )
        print(f"  replay (scene only):      {result['replay_steps_per_s']:7.1f} steps/s")
        print(f"  target >= 20 steps/s: {'met' if result['live_steps_per_s'] >= 20 else 'MISSED'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
