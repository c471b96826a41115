"""Does storing a checkpoint's parameters in float16 change its accuracy? (issue 6)

HeavyGRU, the biggest model, is shipped with float16 parameters
(``recipes/equal-budget.json``). This takes the float32 parameters of a trained model, evaluates
it, rounds its parameters to float16 and back (exactly what ``save_checkpoint`` with
``dtype="float16"`` then ``load_checkpoint`` do; buffers stay float32), and evaluates again on
the same test trajectories with the same sampling seed. It prints both MSE_c and their
difference relative to the standard error of the
mean MSE_c (std / sqrt(n)) and to the paired standard error.

The float32 parameters come from the run's ``last.pt`` (the training state after its last
epoch, always float32) or, for a float32 checkpoint, from ``weights.pt``. When ``last.pt`` is
of the best epoch, the stored float16 ``weights.pt`` must equal the rounding: that is checked
too.

    .venv/bin/python benchmarks/check_half_precision.py                            # world10
    .venv/bin/python benchmarks/check_half_precision.py \
        --checkpoint checkpoints/equal-budget/world27/heavygru
"""

from __future__ import annotations

import argparse
import copy
import math
import sys
from pathlib import Path

import torch

from mepfrnn.checkpoint import (
    load_checkpoint,
    model_class,
    read_manifest,
    safe_torch_load,
)
from mepfrnn.data import DATA_DIR, load_or_simulate
from mepfrnn.errors import MepfrnnError
from mepfrnn.metrics import mse_c
from mepfrnn.models.base import NeuralModel
from mepfrnn.simulate import Trajectories

LAST_NAME = "last.pt"
HALF_NORMAL_MIN = 6.1e-5  # smallest normal float16; below it rounding is absolute, not relative


def float32_model(directory: Path) -> tuple[NeuralModel, str, int | None]:
    """The model with float32 parameters, where they came from, and the epoch of last.pt."""
    manifest = read_manifest(directory)
    last = directory / LAST_NAME
    if last.is_file():
        state = safe_torch_load(last, "training state")
        cls = model_class(manifest.kind)
        model = cls(cls.Config(**manifest.config), manifest.world_model(), manifest.sim)  # type: ignore[attr-defined]
        model.load_state_dict(state["model"])
        return model.eval(), f"{last} (epoch {state['epoch']})", int(state["epoch"])
    if manifest.dtype == "float32":
        model, _ = load_checkpoint(directory)
        return model, f"{directory / 'weights.pt'} (float32)", None
    raise MepfrnnError(
        f"{directory} stores float16 parameters and has no {LAST_NAME}: no float32 weights to "
        "compare with"
    )


def rounded_to_half(model: NeuralModel) -> NeuralModel:
    """A copy whose parameters went through float16 and back (buffers untouched)."""
    copy_ = copy.deepcopy(model)
    with torch.no_grad():
        for parameter in copy_.parameters():
            parameter.copy_(parameter.half().float())
    return copy_


@torch.no_grad()
def errors(model: NeuralModel, data: Trajectories, seed: int, batch: int = 500) -> torch.Tensor:
    """Per-trajectory MSE_c with the model's sampling seeded (as training's validation)."""
    model.generator = torch.Generator().manual_seed(seed)
    parts = []
    for start in range(0, len(data), batch):
        chunk = data.subset(slice(start, start + batch))
        parts.append(mse_c(model(chunk.motions, chunk.measurements).estimates, chunk.states))
    return torch.cat(parts)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    default = Path("checkpoints/equal-budget/world10/heavygru")
    parser.add_argument("--checkpoint", type=Path, default=default)
    parser.add_argument("--trajectories", type=int, default=500, help="test trajectories")
    parser.add_argument("--seed", type=int, default=0, help="the models' sampling seed")
    parser.add_argument("--data-dir", type=Path, default=DATA_DIR)
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    try:
        manifest = read_manifest(args.checkpoint)
        full, source, last_epoch = float32_model(args.checkpoint)
        half = rounded_to_half(full)
        stored_equal: bool | None = None
        if last_epoch is not None and last_epoch == manifest.best.epoch:
            stored, _ = load_checkpoint(args.checkpoint)
            stored_equal = all(
                torch.equal(a, b)
                for a, b in zip(
                    stored.state_dict().values(), half.state_dict().values(), strict=True
                )
            )
        data = load_or_simulate(
            manifest.world_model(), "test", args.trajectories, manifest.sim, args.data_dir
        )
    except MepfrnnError as error:
        print(f"check_half_precision: error: {error}", file=sys.stderr)
        return 2

    with torch.no_grad():
        relative = max(
            float(torch.where(a.abs() >= HALF_NORMAL_MIN, (a - b).abs() / a.abs(), 0.0).max())
            for a, b in zip(full.parameters(), half.parameters(), strict=True)
        )
    e32, e16 = errors(full, data, args.seed), errors(half, data, args.seed)
    n = len(e32)
    m32, m16 = float(e32.mean()), float(e16.mean())
    se = float(e32.std()) / math.sqrt(n)
    paired = e16 - e32
    paired_se = float(paired.std()) / math.sqrt(n)
    print(f"checkpoint        {args.checkpoint} ({manifest.kind}, {manifest.world_name})")
    print(
        f"float32 weights   {source}; manifest best epoch {manifest.best.epoch}, "
        f"stored as {manifest.dtype}"
    )
    if stored_equal is not None:
        print(f"stored weights.pt equal to the float16 rounding: {stored_equal}")
    print(
        f"parameters        {sum(p.numel() for p in full.parameters()):,}; largest relative "
        f"change by rounding {relative:.2e}"
    )
    print(f"test trajectories {n} (seed {args.seed} for the models' sampling)")
    print(f"MSE_c float32     {m32:.6f} (std {float(e32.std()):.4f})")
    print(f"MSE_c float16     {m16:.6f} (std {float(e16.std()):.4f})")
    print(
        f"difference        {m16 - m32:+.6f} = {(m16 - m32) / se:+.4f} standard errors "
        f"(std/sqrt(n) = {se:.4f}); paired standard error {paired_se:.6f}"
    )
    within = abs(m16 - m32) < 2 * se
    print(f"within noise (|difference| < 2 standard errors): {'yes' if within else 'NO'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
