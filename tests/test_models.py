"""The neural filters: parameter counts, the Filter interface, gradients, the weight flaws,
learning on a tiny data set, reproducibility."""

from __future__ import annotations

import math

import pytest
import torch

from mepfrnn.errors import MepfrnnError
from mepfrnn.geometry import nearest_beacons
from mepfrnn.metrics import LOSSES
from mepfrnn.models import MODEL_CLASSES, NeuralFilter, NeuralModel, build_model
from mepfrnn.models.gru import EnsembleGRU, count_parameters
from mepfrnn.simulate import Trajectories, simulate
from mepfrnn.ssm import SimConfig
from mepfrnn.world import World, get_world

SHIPPED = ["world10", "world18", "world27", "labyrinth"]
SIM = SimConfig(steps=15)
SMALL = {"heavygru": {"hidden": 128}}  # full-size HeavyGRU has millions of parameters


@pytest.fixture(autouse=True)
def _one_thread():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="module")
def world10() -> World:
    return get_world("world10")


@pytest.fixture(scope="module")
def tiny(world10: World) -> Trajectories:
    return simulate(world10, 4, SIM, seed=0)


def synthetic_world(width: int, height: int) -> World:
    beacons = [(width * i / 5, height / 2) for i in range(5)]
    return World(name=f"w{width}x{height}", width=width, height=height, beacons=beacons)


def make(
    kind: str,
    world: World,
    sim: SimConfig = SIM,
    data: Trajectories | None = None,
    **config: object,
) -> NeuralModel:
    model = build_model(kind, world, sim, {**SMALL.get(kind, {}), **config})
    if data is not None:
        inputs = torch.cat([data.motions, data.measurements], -1).flatten(0, 1)
        model.set_normalization(inputs.mean(0), inputs.std(0))
    return model


# --- registry and parameter counts ----------------------------------------------------------


def test_registry_kinds_and_class_variables() -> None:
    for kind, cls in MODEL_CLASSES.items():
        assert cls.kind == kind
        expected_loss = "loss_l" if kind.startswith("mepfrnn") else "wmse"
        assert cls.loss_name == expected_loss
        assert cls.world_specific is not kind.startswith("mepfrnn")
        cls.Config()  # every default is valid


def test_build_model_errors_are_one_line(world10: World) -> None:
    with pytest.raises(MepfrnnError, match="unknown model kind 'lstm'"):
        build_model("lstm", world10)
    with pytest.raises(MepfrnnError, match="alpha"):
        build_model("mepfrnn", world10, config={"alpha": 2.0})
    with pytest.raises(MepfrnnError, match="hiden"):
        build_model("pfrnn", world10, config={"hiden": 3})


def test_mepfrnn_parameter_count_is_the_papers_on_every_world() -> None:
    counts = {name: count_parameters(make("mepfrnn", get_world(name))) for name in SHIPPED}
    assert set(counts.values()) == {28_802}, counts
    fixed = {count_parameters(make("mepfrnn-w", get_world(name))) for name in SHIPPED}
    assert len(fixed) == 1 and fixed.pop() > 28_802


@pytest.mark.parametrize(
    ("width", "height", "expected"),
    [(10, 10, 99_472), (18, 18, 214_160), (27, 27, 449_680), (34, 14, 291_984)],
)
def test_pfrnn_parameter_count_matches_the_reference(width: int, height: int, expected: int):
    assert count_parameters(make("pfrnn", synthetic_world(width, height))) == expected


def test_pfrnn_parameter_count_grows_with_world_size() -> None:
    worlds = sorted((get_world(name) for name in SHIPPED), key=lambda w: w.width * w.height)
    counts = [count_parameters(make("pfrnn", world)) for world in worlds]
    assert all(a < b for a, b in zip(counts, counts[1:], strict=False)), counts


@pytest.mark.parametrize("name", ["world10", "labyrinth"])
def test_gru_baselines_are_sized_against_pfrnn(name: str) -> None:
    world = get_world(name)
    pfrnn = count_parameters(make("pfrnn", world))
    heavy = build_model("heavygru", world, SIM, {"sizing": "text"})
    ensemble = build_model("ensemblegru", world, SIM)
    assert abs(count_parameters(heavy) / (30 * pfrnn) - 1) < 0.01
    assert abs(count_parameters(ensemble) / pfrnn - 1) < 0.1
    assert ensemble.num_particles == 30 and heavy.num_particles == 1


def test_heavygru_matches_the_paper_table_by_default() -> None:
    from mepfrnn.models.gru import TABLE1_HEAVYGRU_PARAMETERS, HeavyGRUConfig

    for name, count in TABLE1_HEAVYGRU_PARAMETERS.items():
        heavy = build_model("heavygru", get_world(name), SIM)
        assert abs(count_parameters(heavy) / count - 1) < 0.002, name
    # a config saved before the sizing option existed keeps the text's rule
    assert HeavyGRUConfig(hidden=None, parameter_factor=30.0).sizing == "text"
    assert HeavyGRUConfig().sizing == "table1"


def test_too_small_world_for_the_map_encoder_is_a_clear_error() -> None:
    with pytest.raises(MepfrnnError, match="too small"):
        make("pfrnn", synthetic_world(2, 1))


# --- the Filter interface -------------------------------------------------------------------


@pytest.mark.parametrize("kind", list(MODEL_CLASSES))
def test_every_model_behind_the_filter_interface(kind: str) -> None:
    world = get_world("labyrinth")  # rectangular: width and height must not be mixed up
    sim = SimConfig(steps=100)
    data = simulate(world, 3, sim, seed=1)
    model = make(kind, world, sim, data)
    filt = NeuralFilter(model, world, sim)
    assert filt.num_parameters == count_parameters(model) > 0
    out = filt.run(data.motions, data.measurements, keep_particles=True, seed=0)
    assert out.estimates.shape == (3, 100, 3)
    assert torch.isfinite(out.estimates).all()
    xy = out.estimates[..., :2]
    assert (xy >= 0).all() and (xy[..., 0] <= world.width).all()
    assert (xy[..., 1] <= world.height).all()
    assert (out.estimates[..., 2].abs() <= math.pi + 1e-6).all()
    if model.num_particles == 1:
        assert out.particles is None and out.weights is None
    else:
        k = model.num_particles
        assert out.particles.shape == (3, 100, k, 3) and out.weights.shape == (3, 100, k)
        assert torch.isfinite(out.particles).all() and (out.weights >= 0).all()
        torch.testing.assert_close(out.weights.sum(-1), torch.ones(3, 100))

    # Streaming gives what the whole-sequence run gives under the same seed.
    filt.reset(3, seed=0)
    for t in range(100):
        filt.step(data.motions[:, t], data.measurements[:, t])
    torch.testing.assert_close(filt.estimate(), out.estimates[:, -1], atol=1e-4, rtol=1e-4)
    if model.num_particles > 1:
        torch.testing.assert_close(filt.weights(), out.weights[:, -1], atol=1e-4, rtol=1e-4)
        assert filt.particles().shape == (3, model.num_particles, 3)


@pytest.mark.parametrize("kind", list(MODEL_CLASSES))
def test_same_seed_same_outputs(kind: str, world10: World, tiny: Trajectories) -> None:
    model = make(kind, world10, data=tiny)
    filt = NeuralFilter(model, world10, SIM)
    first = filt.run(tiny.motions, tiny.measurements, keep_particles=True, seed=7)
    again = filt.run(tiny.motions, tiny.measurements, keep_particles=True, seed=7)
    assert torch.equal(first.estimates, again.estimates)
    # A fresh instance loaded with the same state dict reproduces them too.
    copy = make(kind, world10)
    copy.load_state_dict(model.state_dict())
    other = NeuralFilter(copy, world10, SIM).run(tiny.motions, tiny.measurements, seed=7)
    assert torch.equal(first.estimates, other.estimates)
    if isinstance(model, EnsembleGRU) or model.num_particles == 1:
        return  # deterministic models: nothing random to vary
    different = filt.run(tiny.motions, tiny.measurements, seed=8)
    assert not torch.equal(first.estimates, different.estimates)


# --- gradients and the weight flaws ---------------------------------------------------------

# Parameters that provably get no gradient: their contribution to the log-weights is the same
# for every particle of a trajectory, and LogSumExp normalisation cancels it.
NO_GRADIENT = {
    "mepfrnn": ("weight_mlp.",),  # the paper's weight MLP sees only y
    "pfrnn": ("measurement_extractor.", "observation.bias"),  # enters Linear([h, o]) additively
}


@pytest.mark.parametrize("kind", list(MODEL_CLASSES))
def test_gradients_reach_every_parameter(kind: str, world10: World, tiny: Trajectories):
    model = make(kind, world10, data=tiny).train()
    model.generator = torch.Generator().manual_seed(0)
    out = model(tiny.motions, tiny.measurements)
    LOSSES[model.loss_name](out.estimates, tiny.states).backward()
    norms = {
        name: 0.0 if p.grad is None else float(p.grad.norm())
        for name, p in model.named_parameters()
    }
    scale = max(norms.values())
    exempt = NO_GRADIENT.get(kind, ())
    for name, norm in norms.items():
        if name.startswith(exempt):
            assert norm < 1e-5 * scale, f"{name} should get no gradient, got {norm}"
        else:
            assert norm > 1e-7 * scale, f"{name} gets no gradient"


def test_paper_mepfrnn_weights_stay_uniform_and_mepfrnn_w_fixes_it(world10, tiny) -> None:
    spreads = {}
    for kind in ("mepfrnn", "mepfrnn-w"):
        model = make(kind, world10, data=tiny)
        with torch.no_grad():  # make the weight MLP's output large, to leave no doubt
            for p in model.weight_mlp.parameters():
                p.mul_(5.0)
        out = NeuralFilter(model, world10, SIM).run(
            tiny.motions, tiny.measurements, keep_particles=True, seed=0
        )
        spreads[kind] = float((out.weights - 1.0 / model.num_particles).abs().max())
    assert spreads["mepfrnn"] < 1e-5
    assert spreads["mepfrnn-w"] > 1e-2


def test_mepfrnn_s_weights_are_the_sensor_likelihood_of_each_decoded_pose(world10) -> None:
    model = make("mepfrnn-s", world10).eval()
    hidden = torch.rand(2, model.num_particles, model.hidden_size, generator=_seeded(1))
    poses = model.head(hidden)
    # The measurement particle 7 of trajectory 0 (and 3 of trajectory 1) would see, noise-free.
    chosen = torch.tensor([7, 3])
    measured, _ = nearest_beacons(poses[[0, 1], chosen, :2], model.beacons, SIM.num_beacons)
    with torch.no_grad():
        increment = model.weight_increment(hidden, measured)
    assert increment.argmax(-1).tolist() == chosen.tolist()
    assert increment[[0, 1], chosen].abs().max() < 1e-4  # log-likelihood 0: a perfect match
    predicted, _ = nearest_beacons(poses[..., :2], model.beacons, SIM.num_beacons)
    expected = -((predicted - measured[:, None]) ** 2).sum(-1) / (2 * model.sigma**2)
    torch.testing.assert_close(increment, expected)


def test_mepfrnn_s_carries_no_world_in_its_parameters_or_checkpoint() -> None:
    models = {name: make("mepfrnn-s", get_world(name)) for name in SHIPPED}
    counts = {count_parameters(model) for model in models.values()}
    assert counts == {28_768}  # mePFRNN's 28 802 less its weight MLP (35), plus sigma
    state = models["world10"].state_dict()
    assert "beacons" not in state and "log_sigma" in state
    other = models["world27"]
    other.load_state_dict(state)  # strict: the same keys and shapes on another world
    assert other.beacons.shape[0] == len(get_world("world27").beacons)


def test_mepfrnn_s_holds_sigma_when_told_and_a_learned_one_loads_into_it() -> None:
    data = simulate(get_world("world10"), 4, SIM, seed=5)
    held = make("mepfrnn-s", get_world("world10"), sensor_sigma=0.1, learn_sensor_sigma=False)
    assert "log_sigma" not in dict(held.named_parameters())
    assert count_parameters(held) == 28_767  # sigma is no parameter
    optimizer = torch.optim.Adam(held.parameters(), lr=0.1)
    out = held(data.motions, data.measurements)
    LOSSES["wmse"](out.estimates, data.states).backward()
    optimizer.step()
    assert held.sigma.item() == pytest.approx(0.1)  # untouched by training
    learned = make("mepfrnn-s", get_world("world10"))
    assert learned.sigma.item() == pytest.approx(0.3)
    held.load_state_dict(learned.state_dict())  # strict: the same keys
    assert held.sigma.item() == pytest.approx(0.3)  # a checkpoint's sigma wins


def _seeded(seed: int) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


# --- learning -------------------------------------------------------------------------------


@pytest.mark.parametrize("kind", list(MODEL_CLASSES))
def test_each_model_overfits_a_tiny_data_set(kind: str, world10: World, tiny: Trajectories):
    torch.manual_seed(0)
    model = make(kind, world10, data=tiny).train()
    loss_fn = LOSSES[model.loss_name]
    optimizer = torch.optim.RMSprop(model.parameters(), lr=3e-3)

    def loss() -> torch.Tensor:
        model.generator = torch.Generator().manual_seed(0)  # same draws every evaluation
        return loss_fn(model(tiny.motions, tiny.measurements).estimates, tiny.states)

    with torch.no_grad():
        start = float(loss())
    for _ in range(30):
        optimizer.zero_grad()
        loss().backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 5.0)
        optimizer.step()
    with torch.no_grad():
        end = float(loss())
    assert end < 0.3 * start, (start, end)


# --- the vectorised ensemble is K independent GRUs ------------------------------------------


def test_ensemble_members_are_independent_torch_grus(world10: World, tiny: Trajectories) -> None:
    model = make("ensemblegru", world10, data=tiny, members=3).eval()
    with torch.no_grad():
        out = model(tiny.motions, tiny.measurements, keep_particles=True)
        context = model.encoder.context()
        embedded = model.encoder(model.normalize(tiny.motions, tiny.measurements), context)
        for k in range(3):
            gru = torch.nn.GRU(embedded.shape[-1], model.hidden_size, batch_first=True)
            gru.weight_ih_l0.copy_(model.weight_ih[k])
            gru.weight_hh_l0.copy_(model.weight_hh[k])
            gru.bias_ih_l0.copy_(model.bias_ih[k])
            gru.bias_hh_l0.copy_(model.bias_hh[k])
            hidden, _ = gru(embedded)
            raw = hidden @ model.head_weight[k].T + model.head_bias[k]
            xy = torch.sigmoid(raw[..., :2]) * torch.tensor([world10.width, world10.height])
            torch.testing.assert_close(out.particles[:, :, k, :2], xy, atol=1e-5, rtol=1e-4)
            heading = out.particles[:, :, k, 2]
            torch.testing.assert_close(
                torch.cos(heading), torch.cos(raw[..., 2]), atol=1e-5, rtol=1e-4
            )
