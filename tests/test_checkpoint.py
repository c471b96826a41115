"""Checkpoints: round trip, half precision, atomic writes, discovery and every clear error,
on the tiny models of tests/conftest.py (``TinyModel``: world-independent, ``TinyMapModel``:
world-specific) and, once, on every real model kind."""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest
import torch
from conftest import SIM, TINY_CLASSES, tiny_world

import mepfrnn.models as models
from mepfrnn.checkpoint import (
    MANIFEST_NAME,
    WEIGHTS_NAME,
    BestMetrics,
    DataSizes,
    Manifest,
    find_checkpoints,
    load_checkpoint,
    load_filter,
    save_checkpoint,
)
from mepfrnn.errors import MepfrnnError
from mepfrnn.models.base import NeuralFilter, NeuralModel
from mepfrnn.simulate import simulate
from mepfrnn.specs import build_filter
from mepfrnn.world import World


def make_model(
    kind: str = "tiny", world: World | None = None, seed: int = 0, **config
) -> NeuralModel:
    torch.manual_seed(seed)
    cls = TINY_CLASSES[kind]
    model = cls(cls.Config(**config), world or tiny_world(), SIM)
    model.set_normalization(torch.rand(3 + SIM.num_beacons), torch.rand(3 + SIM.num_beacons) + 0.5)
    return model


def make_manifest(
    model: NeuralModel, world: World, dtype: str = "float32", mse: float = 1.0
) -> Manifest:
    return Manifest.for_model(
        model,
        world,
        SIM,
        data=DataSizes(train=10, val=5),
        epochs=3,
        best=BestMetrics(val_mse_c=mse, val_fse=0.5, epoch=2),
        dtype=dtype,
    )


def save(
    directory: Path,
    kind: str = "tiny",
    world: World | None = None,
    seed: int = 0,
    dtype: str = "float32",
    mse: float = 1.0,
) -> NeuralModel:
    world = world or tiny_world()
    model = make_model(kind, world, seed)
    save_checkpoint(directory, model, make_manifest(model, world, dtype, mse))
    return model


def outputs(model_or_filter, world: World) -> torch.Tensor:
    data = simulate(world, 4, SIM, seed=5)
    filt = (
        model_or_filter
        if isinstance(model_or_filter, NeuralFilter)
        else NeuralFilter(model_or_filter, world, SIM)
    )
    out = filt.run(data.motions, data.measurements, keep_particles=True, seed=0)
    return torch.cat([out.estimates.flatten(), out.particles.flatten()])


# --- round trips --------------------------------------------------------------------------


def test_round_trip_gives_identical_outputs(tmp_path: Path, tiny_kinds: None) -> None:
    world = tiny_world()
    model = save(tmp_path / "ck")
    loaded, manifest = load_checkpoint(tmp_path / "ck", world)
    assert manifest.kind == "tiny" and manifest.world_fingerprint == world.fingerprint()
    assert not loaded.training
    expected = outputs(model, world)
    assert torch.equal(outputs(loaded, world), expected)
    assert torch.equal(outputs(load_filter(tmp_path / "ck", world), world), expected)
    # Without a world the manifest's own world is used.
    assert torch.equal(outputs(load_checkpoint(tmp_path / "ck")[0], world), expected)


def test_seed_matters_so_round_trip_check_is_meaningful(tiny_kinds: None) -> None:
    world = tiny_world()
    filt = NeuralFilter(make_model(), world, SIM)
    data = simulate(world, 4, SIM, seed=5)
    a = filt.run(data.motions, data.measurements, seed=0).estimates
    b = filt.run(data.motions, data.measurements, seed=1).estimates
    assert not torch.equal(a, b)


def test_build_filter_accepts_a_checkpoint_directory(tmp_path: Path, tiny_kinds: None) -> None:
    from mepfrnn.filters.registry import FILTER_MODULES

    for module in FILTER_MODULES:  # the registry imports the classical filters first
        pytest.importorskip(module)
    world = tiny_world()
    save(tmp_path / "ck")
    filt = build_filter(str(tmp_path / "ck"), world)
    assert isinstance(filt, NeuralFilter) and filt.kind == "tiny" and filt.num_particles == 2


def test_half_precision_is_smaller_and_loads_as_float32(tmp_path: Path, tiny_kinds: None) -> None:
    world = tiny_world()
    model = make_model(hidden=64)
    save_checkpoint(tmp_path / "full", model, make_manifest(model, world))
    save_checkpoint(tmp_path / "half", model, make_manifest(model, world, "float16"))
    full = (tmp_path / "full" / WEIGHTS_NAME).stat().st_size
    half = (tmp_path / "half" / WEIGHTS_NAME).stat().st_size
    assert half < 0.7 * full
    stored = torch.load(tmp_path / "half" / WEIGHTS_NAME, weights_only=True)
    assert stored["cell.weight_ih"].dtype == torch.float16
    assert stored["input_std"].dtype == torch.float32  # buffers stay exact
    loaded, manifest = load_checkpoint(tmp_path / "half", world)
    assert manifest.dtype == "float16"
    assert all(p.dtype == torch.float32 for p in loaded.parameters())
    assert torch.equal(loaded.input_std, model.input_std)
    assert torch.allclose(outputs(loaded, world), outputs(model, world), atol=0.05)


def test_world_independent_model_loads_on_any_world(tmp_path: Path, tiny_kinds: None) -> None:
    save(tmp_path / "ck")
    other = tiny_world("other", shift=1.0)
    model, manifest = load_checkpoint(tmp_path / "ck", other)
    assert manifest.world_name == "tiny6" and model.world_meta["name"] == "other"


# --- errors -------------------------------------------------------------------------------


def one_line_error(call) -> str:
    with pytest.raises(MepfrnnError) as info:
        call()
    message = str(info.value)
    assert "\n" not in message
    return message


def test_missing_directory_and_files(tmp_path: Path, tiny_kinds: None) -> None:
    assert "checkpoint not found" in one_line_error(lambda: load_checkpoint(tmp_path / "nope"))
    save(tmp_path / "ck")
    (tmp_path / "ck" / WEIGHTS_NAME).unlink()
    assert "weights not found" in one_line_error(lambda: load_checkpoint(tmp_path / "ck"))
    (tmp_path / "ck" / MANIFEST_NAME).unlink()
    assert "has no manifest.json" in one_line_error(lambda: load_checkpoint(tmp_path / "ck"))
    (tmp_path / "file").write_text("x")
    assert "not a checkpoint directory" in one_line_error(
        lambda: load_checkpoint(tmp_path / "file")
    )


@pytest.mark.parametrize("damage", ["garbage", "truncated", "empty", "not-a-dict"])
def test_corrupt_weights(tmp_path: Path, tiny_kinds: None, damage: str) -> None:
    save(tmp_path / "ck")
    path = tmp_path / "ck" / WEIGHTS_NAME
    if damage == "garbage":
        path.write_bytes(os.urandom(500))
    elif damage == "truncated":
        path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    elif damage == "empty":
        path.write_bytes(b"")
    else:
        torch.save([torch.zeros(3)], path)
    message = one_line_error(lambda: load_checkpoint(tmp_path / "ck"))
    assert "corrupt checkpoint weights" in message and str(path) in message


def test_weights_that_would_run_code_are_refused(tmp_path: Path, tiny_kinds: None) -> None:
    marker = tmp_path / "pwned"

    class Evil:
        def __reduce__(self):
            return (Path.touch, (marker,))

    save(tmp_path / "ck")
    torch.save({"x": Evil()}, tmp_path / "ck" / WEIGHTS_NAME)
    assert "corrupt checkpoint weights" in one_line_error(lambda: load_checkpoint(tmp_path / "ck"))
    assert not marker.exists()


@pytest.mark.parametrize(
    ("content", "expected"),
    [
        ("{not json", "corrupt checkpoint manifest"),
        ("[1, 2]", "not a JSON object"),
        ('{"format_version": 1, "kind": "tiny"}', "field 'world_specific': Field required"),
        ('{"format_version": 99}', "unknown format version 99"),
        ("{}", "unknown format version None"),
    ],
)
def test_corrupt_manifest(tmp_path: Path, tiny_kinds: None, content: str, expected: str) -> None:
    save(tmp_path / "ck")
    (tmp_path / "ck" / MANIFEST_NAME).write_text(content)
    assert expected in one_line_error(lambda: load_checkpoint(tmp_path / "ck"))


def test_foreign_kind_and_unknown_kind(tmp_path: Path, tiny_kinds: None) -> None:
    save(tmp_path / "ck")
    message = one_line_error(lambda: load_checkpoint(tmp_path / "ck", kind="tinymap"))
    assert "holds a 'tiny' model, not the 'tinymap' requested" in message
    manifest = json.loads((tmp_path / "ck" / MANIFEST_NAME).read_text())
    manifest["kind"] = "martian"
    (tmp_path / "ck" / MANIFEST_NAME).write_text(json.dumps(manifest))
    assert "unknown model kind 'martian'" in one_line_error(
        lambda: load_checkpoint(tmp_path / "ck")
    )


def test_world_specific_checkpoint_refuses_another_world(tmp_path: Path, tiny_kinds: None) -> None:
    save(tmp_path / "ck", kind="tinymap")
    load_checkpoint(tmp_path / "ck", tiny_world())  # its own world is fine
    other = tiny_world("other", shift=1.0)
    message = one_line_error(lambda: load_filter(tmp_path / "ck", other))
    assert "trained for world 'tiny6'" in message and "world-specific" in message
    assert other.fingerprint() in message


def test_state_dict_shape_mismatch(tmp_path: Path, tiny_kinds: None) -> None:
    save(tmp_path / "ck")
    manifest = json.loads((tmp_path / "ck" / MANIFEST_NAME).read_text())
    manifest["config"]["hidden"] = 16
    (tmp_path / "ck" / MANIFEST_NAME).write_text(json.dumps(manifest))
    message = one_line_error(lambda: load_checkpoint(tmp_path / "ck"))
    assert "do not fit the tiny model" in message and "shape" in message
    manifest["config"] = {"hidden": "wide"}
    (tmp_path / "ck" / MANIFEST_NAME).write_text(json.dumps(manifest))
    assert "model config" in one_line_error(lambda: load_checkpoint(tmp_path / "ck"))


@pytest.mark.parametrize(
    ("field", "value", "expected"),
    [
        ("num_parameters", 12345, "manifest says 12345 parameters but its config builds"),
        ("best", {"val_mse_c": float("nan"), "val_fse": 1.0, "epoch": 1}, "finite number"),
    ],
)
def test_manifest_that_disagrees_or_holds_nan_is_refused(
    tmp_path: Path, tiny_kinds: None, field: str, value: object, expected: str
) -> None:
    save(tmp_path / "ck")
    manifest = json.loads((tmp_path / "ck" / MANIFEST_NAME).read_text())
    manifest[field] = value
    (tmp_path / "ck" / MANIFEST_NAME).write_text(json.dumps(manifest))
    assert expected in one_line_error(lambda: load_checkpoint(tmp_path / "ck"))


def test_missing_keys_in_weights(tmp_path: Path, tiny_kinds: None) -> None:
    save(tmp_path / "ck")
    path = tmp_path / "ck" / WEIGHTS_NAME
    state = torch.load(path, weights_only=True)
    del state["head.bias"]
    torch.save(state, path)
    assert "missing 'head.bias'" in one_line_error(lambda: load_checkpoint(tmp_path / "ck"))


# --- atomicity ----------------------------------------------------------------------------


@pytest.mark.parametrize("crash_at", [1, 2])
def test_a_crash_while_saving_keeps_the_previous_checkpoint(
    tmp_path: Path, tiny_kinds: None, monkeypatch: pytest.MonkeyPatch, crash_at: int
) -> None:
    """Die at the weights rename (1) or the manifest rename (2): the directory still loads."""
    world = tiny_world()
    old = save(tmp_path / "ck", seed=0, mse=2.0)
    new = make_model(seed=1)
    real_replace = os.replace
    calls = []

    def dying_replace(src, dst):
        calls.append(dst)
        if len(calls) == crash_at:
            raise KeyboardInterrupt  # as if killed here
        real_replace(src, dst)

    monkeypatch.setattr(os, "replace", dying_replace)
    with pytest.raises(KeyboardInterrupt):
        save_checkpoint(tmp_path / "ck", new, make_manifest(new, world, mse=1.0))
    monkeypatch.setattr(os, "replace", real_replace)
    loaded, manifest = load_checkpoint(tmp_path / "ck", world)
    expected = old if crash_at == 1 else new  # weights are renamed first
    assert torch.equal(outputs(loaded, world), outputs(expected, world))
    assert manifest.best.val_mse_c == 2.0  # the manifest is the previous one in both cases
    assert sorted(p.name for p in (tmp_path / "ck").iterdir()) == [MANIFEST_NAME, WEIGHTS_NAME]


# --- discovery ----------------------------------------------------------------------------


def test_find_checkpoints_filters_by_world(tmp_path: Path, tiny_kinds: None) -> None:
    world, other = tiny_world(), tiny_world("other", shift=1.0)
    save(tmp_path / "tiny6" / "tiny", mse=0.5)
    save(tmp_path / "tiny6" / "tinymap", kind="tinymap")
    save(tmp_path / "other" / "tinymap", kind="tinymap", world=other)
    (tmp_path / "broken").mkdir()
    (tmp_path / "broken" / MANIFEST_NAME).write_text("{oops")
    everything = find_checkpoints(tmp_path)
    assert [i.path.relative_to(tmp_path).as_posix() for i in everything] == [
        "other/tinymap",
        "tiny6/tiny",
        "tiny6/tinymap",
    ]
    first = everything[1]
    assert (first.kind, first.world_name, first.val_mse_c) == ("tiny", "tiny6", 0.5)
    assert first.fingerprint == world.fingerprint() and first.error is None
    on_other = {i.path.relative_to(tmp_path).as_posix() for i in find_checkpoints(tmp_path, other)}
    assert on_other == {"other/tinymap", "tiny6/tiny"}  # tiny is world-independent
    broken = [i for i in find_checkpoints(tmp_path, include_broken=True) if i.error]
    assert len(broken) == 1 and "corrupt checkpoint manifest" in broken[0].error
    assert "unusable" in broken[0].label and "MSE_c" in first.label
    assert find_checkpoints(tmp_path / "missing") == []


# --- the real models, once they exist ------------------------------------------------------


REAL_KINDS = sorted(set(models.MODEL_CLASSES) - set(TINY_CLASSES))


@pytest.mark.parametrize("kind", REAL_KINDS)
def test_real_model_round_trip(tmp_path: Path, kind: str) -> None:
    world = tiny_world()
    cls = models.MODEL_CLASSES[kind]
    torch.manual_seed(0)
    model = cls(cls.Config(), world, SIM)
    save_checkpoint(tmp_path / "ck", model, make_manifest(model, world))
    loaded, manifest = load_checkpoint(tmp_path / "ck", world, kind=kind)
    assert manifest.world_specific == cls.world_specific
    assert torch.equal(outputs_any(loaded, world), outputs_any(model, world))
    other = tiny_world("other", shift=1.0)
    if cls.world_specific:
        assert "world-specific" in one_line_error(lambda: load_checkpoint(tmp_path / "ck", other))
    else:
        load_checkpoint(tmp_path / "ck", other)


def outputs_any(model: NeuralModel, world: World) -> torch.Tensor:
    data = simulate(world, 3, SIM, seed=5)
    return NeuralFilter(model, world, SIM).run(data.motions, data.measurements, seed=0).estimates
