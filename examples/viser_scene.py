"""A minimal viser scene of a filter: the world's obstacles and beacons, the true pose and a
particle filter's cloud, stepped live. (The lab, ``mepfrnn serve``, is this plus controls.)

    python examples/viser_scene.py --world world27 --particles 500    # open http://127.0.0.1:8080
    python examples/viser_scene.py --steps 5 --port 8099               # five steps, then exit
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import viser

from mepfrnn.simulate import simulate
from mepfrnn.specs import build_filter
from mepfrnn.ssm import SimConfig
from mepfrnn.world import get_world


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--world", default="world10")
    parser.add_argument("--particles", type=int, default=500)
    parser.add_argument("--steps", type=int, default=0, help="exit after this many (0: loop)")
    parser.add_argument("--port", type=int, default=8080)
    args = parser.parse_args()

    world = get_world(args.world)
    sim = SimConfig()
    server = viser.ViserServer(host="127.0.0.1", port=args.port)

    # The map: one box per obstacle cell, a sphere per beacon (z is up, the world is z = 0).
    iy, ix = np.nonzero(world.blocked)
    if len(ix):
        cells = np.stack([ix + 0.5, iy + 0.5, np.full(len(ix), 0.25)], -1).astype(np.float32)
        server.scene.add_batched_meshes_simple(
            "/world/obstacles",
            vertices=_box(0.5),
            faces=_BOX_FACES,
            batched_positions=cells,
            batched_wxyzs=np.tile([1.0, 0.0, 0.0, 0.0], (len(cells), 1)),
            batched_colors=(90, 90, 100),
        )
    beacons = np.concatenate([world.beacon_array, np.full((len(world.beacons), 1), 0.6)], -1)
    server.scene.add_point_cloud(
        "/world/beacons", points=beacons.astype(np.float32), colors=(250, 200, 0), point_size=0.3
    )

    data = simulate(world, 1, sim, seed=0)
    pf = build_filter(f"pf:{args.particles}", world, sim)
    step = 0
    while args.steps == 0 or step < args.steps:
        t = step % sim.steps
        if t == 0:
            pf.reset(1, seed=step)
        pf.step(data.motions[:, t], data.measurements[:, t])
        cloud = pf.particles()[0, :, :2].numpy()  # (K, 2) particle positions
        points = np.concatenate([cloud, np.full((len(cloud), 1), 0.05)], -1).astype(np.float32)
        server.scene.add_point_cloud(
            "/pf/particles", points=points, colors=pf.color, point_size=0.08
        )
        x, y = data.states[0, t, :2].tolist()
        server.scene.add_icosphere("/truth", radius=0.15, position=(x, y, 0.1), color=(0, 0, 0))
        ex, ey = pf.estimate()[0, :2].tolist()
        server.scene.add_icosphere(
            "/pf/estimate", radius=0.15, position=(ex, ey, 0.1), color=pf.color
        )
        step += 1
        time.sleep(0.05)
    server.stop()
    print(f"{step} steps of {pf.name} on {world.name} shown")


_BOX_FACES = np.array(
    [[0, 1, 2], [0, 2, 3], [4, 6, 5], [4, 7, 6], [0, 4, 5], [0, 5, 1],
     [1, 5, 6], [1, 6, 2], [2, 6, 7], [2, 7, 3], [3, 7, 4], [3, 4, 0]],
    dtype=np.uint32,
)  # fmt: skip


def _box(half: float) -> np.ndarray:
    """The 8 corners of a cube of side 2 * half around the origin."""
    corners = [(-1, -1, -1), (1, -1, -1), (1, 1, -1), (-1, 1, -1)]
    corners += [(-1, -1, 1), (1, -1, 1), (1, 1, 1), (-1, 1, 1)]
    return np.array(corners, dtype=np.float32) * half


if __name__ == "__main__":
    main()
