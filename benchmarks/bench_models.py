"""Speed of the neural filters: the fused (compiled) step against the plain reference cell.

Per model and implementation (``plain``: the unfused reference cell, ``fused``: the compiled
step in float32, ``fused-bf16``: the compiled step with bfloat16 matmuls): seconds per optimizer
step (forward + backward + gradient clipping + RMSProp) on a batch of 150 x 100-step
trajectories, inference milliseconds per step (eval mode, no gradients) through ``forward`` at
batch 1 and batch 150, and the streaming ``step`` the lab uses at batch 1, plus the compile
(warm-up) time of the first training call and the seconds waited for the stream's background
compile (the fused stream runs eagerly until it is done; the timed streams are compiled).
The implementations are timed round-robin in one run and each figure is the best of
``--repeats`` (the machine is shared: the best run is the least disturbed one), so the ratios
compare like with like. HeavyGRU runs on torch's fused GRU
kernel and EnsembleGRU on batched matmuls: they have one implementation.

    .venv/bin/python benchmarks/bench_models.py                       # all models, labyrinth
    .venv/bin/python benchmarks/bench_models.py --models mepfrnn pfrnn --threads 1
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable

import torch

from mepfrnn.devices import machine_name
from mepfrnn.metrics import LOSSES
from mepfrnn.models import MODEL_CLASSES, NeuralModel, build_model
from mepfrnn.models.base import bfloat16_pays
from mepfrnn.models.fused import wait_for_warmups
from mepfrnn.models.particle import ParticleGRU
from mepfrnn.simulate import Trajectories, simulate
from mepfrnn.ssm import SimConfig
from mepfrnn.world import get_world

IMPLEMENTATIONS = {"plain": (False, "float32"), "fused": (True, "float32")}
IMPLEMENTATIONS["fused-bf16"] = (True, "bfloat16")


def timed(run: Callable[[], object]) -> float:
    start = time.perf_counter()
    run()
    return time.perf_counter() - start


def train_step(model: NeuralModel, data: Trajectories) -> Callable[[], None]:
    optimizer = torch.optim.RMSprop(model.parameters(), lr=5e-4)
    loss_fn = LOSSES[model.loss_name]

    def run() -> None:
        model.train()
        optimizer.zero_grad(set_to_none=True)
        out = model(data.motions, data.measurements)
        loss_fn(out.estimates, data.states).backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 5.0)
        optimizer.step()

    return run


def inference(model: NeuralModel, data: Trajectories, batch: int) -> Callable[[], None]:
    motions, measurements = data.motions[:batch], data.measurements[:batch]

    @torch.no_grad()
    def run() -> None:
        model.eval()
        model(motions, measurements)

    return run


def streaming(model: NeuralModel, data: Trajectories) -> Callable[[], None]:
    motions, measurements = data.motions[:1], data.measurements[:1]

    @torch.no_grad()
    def run() -> None:
        model.eval()
        state = model.initial_state(1)
        for t in range(motions.shape[1]):
            state, _ = model.step(state, motions[:, t], measurements[:, t])

    return run


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--world", default="labyrinth")
    parser.add_argument("--models", nargs="+", default=list(MODEL_CLASSES))
    parser.add_argument("--batch", type=int, default=150)
    parser.add_argument("--steps", type=int, default=100)
    parser.add_argument("--repeats", type=int, default=5, help="timed runs per figure")
    parser.add_argument("--threads", type=int, default=0, help="torch threads (0: default)")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)

    world = get_world(args.world)
    sim = SimConfig(steps=args.steps)
    data = simulate(world, args.batch, sim, seed=args.seed)
    inputs = torch.cat([data.motions, data.measurements], -1).reshape(-1, 3 + sim.num_beacons)
    print(
        f"world {world.name} ({world.width}x{world.height}), batch {args.batch} x "
        f"{args.steps} steps, torch {torch.__version__}, {torch.get_num_threads()} threads, "
        f"best of {args.repeats}"
    )
    print(f"machine: {machine_name()}")
    implementations = dict(IMPLEMENTATIONS)
    if not bfloat16_pays("cpu"):
        del implementations["fused-bf16"]
        print("fused-bf16 skipped: this CPU emulates bfloat16 matmuls (no AMX, no AVX-512 BF16)")
    print(
        f"{'model':<12} {'impl':<11} {'params':>9} {'compile s':>9} {'train s/step':>12} "
        f"{'ms/step b1':>10} {'ms/step b' + str(args.batch):>12} {'stream b1':>9} "
        f"{'stream compile s':>16}"
    )
    for kind in args.models:
        base = build_model(kind, world, sim)
        base.set_normalization(inputs.mean(0), inputs.std(0))
        impls = implementations if isinstance(base, ParticleGRU) else {"plain": (False, "float32")}
        models: dict[str, NeuralModel] = {}
        compile_seconds: dict[str, float] = {}
        stream_compile: dict[str, float] = {}
        for name, (fused, precision) in impls.items():
            model = build_model(kind, world, sim)
            model.load_state_dict(base.state_dict())
            model.fused, model.precision = fused, precision
            models[name] = model
            first = timed(train_step(model, data))
            steady = timed(train_step(model, data))
            compile_seconds[name] = max(0.0, first - steady)
            for run in (inference(model, data, 1), inference(model, data, args.batch)):
                run()  # compile the eval graphs outside the timed runs
            streaming(model, data)()  # starts the stream's background compile (fused)
            stream_compile[name] = wait_for_warmups()
        figures: dict[str, list[list[float]]] = {name: [[], [], [], []] for name in models}
        for _ in range(args.repeats):
            for name, model in models.items():  # round-robin: every implementation per round
                runs = (
                    train_step(model, data),
                    inference(model, data, 1),
                    inference(model, data, args.batch),
                    streaming(model, data),
                )
                for column, run in zip(figures[name], runs, strict=True):
                    column.append(timed(run))
        params = sum(p.numel() for p in base.parameters())
        for name, (train, single, full, stream) in figures.items():
            per_step = 1e3 / args.steps
            print(
                f"{kind:<12} {name:<11} {params:>9} {compile_seconds[name]:>9.1f} "
                f"{min(train):>12.3f} {min(single) * per_step:>10.3f} "
                f"{min(full) * per_step:>12.3f} {min(stream) * per_step:>9.3f} "
                f"{stream_compile[name]:>16.1f}",
                flush=True,
            )


if __name__ == "__main__":
    main()
