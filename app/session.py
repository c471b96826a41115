"""One browser tab's state: its world, trajectory, filter slots, recorded history and time.

A :class:`Session` knows nothing about viser. Views subscribe as :class:`SessionListener` and
get a :class:`Frame` (a read-only snapshot of one time step) whenever what is shown changes.
Every public method takes the session's lock, so GUI callbacks, the playback thread and
background job events can call it from any thread. User errors raise ``MepfrnnError``; the
controls turn them into notifications.
"""

from __future__ import annotations

import logging
import math
import threading
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from pydantic import ValidationError

from mepfrnn.errors import MepfrnnError, describe_validation_error
from mepfrnn.explain import commanded_step, ess, kidnap_pose, measured_beacons
from mepfrnn.filters.base import Color
from mepfrnn.kinds import title
from mepfrnn.lab.catalog import CheckpointCatalog, CheckpointChoice, WorldCatalog
from mepfrnn.lab.filters import SlotConfig, default_slots, particle_range
from mepfrnn.lab.history import FilterTrack, Trajectory, splice
from mepfrnn.simulate import simulate
from mepfrnn.specs import build_filter
from mepfrnn.ssm import SimConfig
from mepfrnn.world import World

log = logging.getLogger(__name__)

MAX_SEED = 2**31 - 1
#: The resampling schemes the particle filters offer (mepfrnn.filters.resampling).
RESAMPLING_SCHEMES = ("multinomial", "systematic")
#: The phases of one particle-filter step, in the order phase stepping shows them.
PHASES = ("predict", "weight", "resample")


@dataclass(frozen=True)
class FilterFrame:
    """One filter at one time step, ready to draw."""

    slot: str
    name: str
    color: Color
    estimate: np.ndarray  # (3,)
    path: np.ndarray  # (t, 2) estimates of steps 1..t
    particles: np.ndarray | None  # (K, 3)
    weights: np.ndarray | None  # (K,)
    error: float  # xy error now
    mse: float  # MSE_c over steps 1..t
    errors: np.ndarray  # (t,) xy error of steps 1..t
    error_max: float = math.nan  # the largest xy error recorded so far in the whole run
    source: str = ""  # what it runs: the checkpoint (relative to the catalog root), or ""
    ess: float = math.nan  # effective sample size of the weights drawn
    ess_path: np.ndarray | None = None  # (t,) effective sample size after steps 1..t
    phased: bool = False  # drawn in the frame's phase (a particle filter in phase stepping)
    resampled: bool | None = None  # the cloud of step t was resampled (None: not known yet)


@dataclass(frozen=True)
class Frame:
    """Everything shown at time ``t`` (1..steps): the truth so far and every enabled filter."""

    world: World
    seed: int
    t: int
    steps: int
    true_path: np.ndarray  # (t + 1, 2): the start, then the positions after steps 1..t
    true_pose: np.ndarray  # (3,)
    filters: tuple[FilterFrame, ...]
    measurement: np.ndarray | None = None  # (k,) the noisy ranges measured after step t
    phase: str | None = None  # in phase stepping: predict, weight or resample (else None)
    measured: np.ndarray | None = None  # (k,) the beacons they came from (nearest first)


class SessionListener:
    """Receives a session's changes (override what you need; all run under the session lock)."""

    def on_world(self, session: Session, world: World) -> None:
        """The world changed (and with it the trajectory)."""

    def on_slots(self, session: Session) -> None:
        """Filter slots changed: enabled, counts, checkpoints or the offered checkpoints."""

    def on_frame(self, session: Session, frame: Frame) -> None:
        """What is shown changed: time, trajectory or filters."""

    def on_problem(self, session: Session, message: str) -> None:
        """Something the user asked for only partly worked (a filter failed and was switched
        off, a slot lost its checkpoint); the change itself went through."""


def parse_seed(text: str, random_button: str | None = None) -> int:
    """A seed typed by the user: a whole number in [0, 2**31 - 1]. ``random_button`` names the
    button that draws one, where the form has one (the empty-seed message points to it)."""
    text = text.strip()
    if not text:
        where = f" or press {random_button}" if random_button else ""
        raise MepfrnnError(f"the seed is empty: type a whole number{where}")
    try:
        seed = int(text)
    except ValueError:
        raise MepfrnnError(f"seed '{text}' is not a whole number") from None
    if not 0 <= seed <= MAX_SEED:
        raise MepfrnnError(f"seed {seed} is outside 0..{MAX_SEED}")
    return seed


class Session:
    """The lab state of one tab."""

    def __init__(
        self,
        worlds: WorldCatalog,
        checkpoints: CheckpointCatalog,
        sim: SimConfig | None = None,
        device: torch.device | str = "cpu",
    ) -> None:
        self.worlds = worlds
        self.checkpoints = checkpoints
        self.sim = sim or SimConfig()
        self.device = torch.device(device)
        self.lock = threading.RLock()
        self.listeners: list[SessionListener] = []
        self.slots: dict[str, SlotConfig] = {s.kind: s for s in default_slots()}
        self.tracks: dict[str, FilterTrack] = {}
        self.world: World | None = None
        self.trajectory: Trajectory | None = None
        self.time = 1
        self.phase: str | None = None  # phase stepping on: the shown phase of step `time`
        self.driving = False  # driven by hand: the future is "stay put" until the next command

    # --- reading ----------------------------------------------------------------------------

    @property
    def steps(self) -> int:
        return self.trajectory.steps if self.trajectory is not None else self.sim.steps

    def checkpoint_choices(self, kind: str) -> list[CheckpointChoice]:
        """Checkpoints of this kind that fit the current world, best first."""
        if self.world is None:
            return []
        return self.checkpoints.for_world(self.world, kind)

    def native_checkpoint(self, kind: str) -> Path | None:
        """The best checkpoint of this kind trained on the current world, or None. Only these
        are chosen by default: a mePFRNN's size is world-independent, its knowledge is not (a
        world10 checkpoint on an unseen map can do worse than guessing the free-space mean)."""
        world = self.world
        for choice in self.checkpoint_choices(kind):
            if world is not None and choice.world_name == world.name:
                return choice.path
        return None

    def checkpoint_world(self, kind: str) -> str | None:
        """The world the slot's chosen checkpoint was trained on, when that is not the current
        world (None for a native checkpoint, a classical slot or no checkpoint)."""
        slot = self.slots.get(kind)
        if slot is None or slot.checkpoint is None or self.world is None:
            return None
        for choice in self.checkpoint_choices(kind):
            if choice.path == slot.checkpoint:
                other = choice.world_name and choice.world_name != self.world.name
                return choice.world_name if other else None
        return None

    def checkpoint_source(self, kind: str) -> str:
        """What a neural slot runs, for the numbers table: the checkpoint's folder relative to
        the catalog root (and the world it was trained on when that is not this one)."""
        slot = self.slots.get(kind)
        if slot is None or slot.classical or slot.checkpoint is None:
            return ""
        try:
            where = str(slot.checkpoint.relative_to(self.checkpoints.root))
        except ValueError:
            where = slot.checkpoint.name
        other = self.checkpoint_world(kind)
        return f"{where} (trained on {other})" if other else where

    @property
    def complete(self) -> bool:
        """True when every enabled filter's whole history is recorded."""
        with self.lock:
            return all(track.complete for track in self.tracks.values())

    def frame(self) -> Frame:
        """The snapshot of the current time step."""
        with self.lock:
            world, traj, t = self._require()
            filters = []
            failed = False
            phase = self.phase
            for kind, track in list(self.tracks.items()):
                ahead = t + 1 if phase == "resample" and track.has_phases else t
                if not self._advance(track, ahead):
                    failed = True
                    continue
                cloud = track.cloud(t)
                phased = phase is not None and track.has_phases and cloud is not None
                if phased:
                    assert phase is not None
                    cloud = track.phase_cloud(t, phase)
                filters.append(
                    FilterFrame(
                        slot=kind,
                        name=track.label,
                        color=track.color,
                        estimate=track.estimates[t - 1].astype(np.float64),
                        path=track.estimates[:t, :2].astype(np.float64),
                        particles=None if cloud is None else cloud[0],
                        weights=None if cloud is None else cloud[1],
                        error=track.error(t),
                        mse=track.running_mse(t),
                        errors=track.errors(t),
                        source=self.checkpoint_source(kind),
                        error_max=track.error_max,
                        ess=math.nan if cloud is None else ess(cloud[1]),
                        ess_path=None if cloud is None else track.ess[:t],
                        phased=phased,
                        resampled=track.resampled(t),
                    )
                )
            if failed:
                self._emit_slots()
            true_path = np.concatenate([traj.start[None, :2], traj.states[:t, :2]], axis=0)
            measurement = traj.measurements[0, t - 1].numpy().astype(np.float64)
            measured, _ = measured_beacons(world, traj.states[t - 1, :2], len(measurement))
            return Frame(
                world=world,
                seed=traj.seed,
                t=t,
                steps=traj.steps,
                true_path=true_path,
                true_pose=traj.states[t - 1].copy(),
                filters=tuple(filters),
                measurement=measurement,
                measured=measured,
                phase=phase,
            )

    def _require(self) -> tuple[World, Trajectory, int]:
        if self.world is None or self.trajectory is None:
            raise MepfrnnError("no world loaded yet")
        return self.world, self.trajectory, self.time

    # --- changing ---------------------------------------------------------------------------

    def set_world(self, name: str | World, seed: int | None = None) -> None:
        """Switch to a world by name and start a new trajectory in it (the same seed unless
        given). Neural slots keep a checkpoint only if it fits the new world. A ``World``
        object is shown as it is, without the catalog (the editor's unsaved drafts)."""
        with self.lock:
            world = name if isinstance(name, World) else self.worlds.get(name)
            first = self.world is None
            if seed is None:
                seed = self.trajectory.seed if self.trajectory is not None else 0
            trajectory = Trajectory.simulate(world, seed, self.sim)  # may raise: commit after
            self.world, self.trajectory, self.time = world, trajectory, 1
            self.driving = False
            self._fit_checkpoints_to_world()
            if first:  # a new tab shows every filter that has a checkpoint for its world
                for kind, slot in self.slots.items():
                    if not slot.classical and slot.checkpoint is not None:
                        self.slots[kind] = slot.with_(enabled=True)
            self._rebuild_all()
            for listener in list(self.listeners):
                listener.on_world(self, world)
            self._emit_slots()
            self._emit_frame()

    def new_trajectory(self, seed: int, start_xy: tuple[float, float] | None = None) -> None:
        """A new trajectory in the current world; ``start_xy`` picks where it starts (its
        heading is drawn from the seed)."""
        with self.lock:
            world = self._require()[0]
            if not 0 <= seed <= MAX_SEED:
                raise MepfrnnError(f"seed {seed} is outside 0..{MAX_SEED}")
            start = None
            if start_xy is not None:
                x, y = (float(v) for v in start_xy)
                if not (math.isfinite(x) and math.isfinite(y)):
                    raise MepfrnnError("the start position is not a finite point")
                free = world.tensors().is_free(torch.tensor([[x, y]], dtype=torch.float32))
                if not bool(free[0]):
                    raise MepfrnnError(
                        f"start ({x:.2f}, {y:.2f}) lies in an obstacle or outside the world"
                    )
                heading = np.random.default_rng(seed).uniform(-math.pi, math.pi)
                start = np.array([x, y, heading])
            self.trajectory = Trajectory.simulate(world, seed, self.sim, start=start)
            self.driving = False
            self.time = 1
            self._rebuild_all()
            self._emit_slots()
            self._emit_frame()

    def show_trajectory(self, trajectory: Trajectory, time: int = 1) -> None:
        """Show a trajectory made elsewhere (e.g. a failure found by the failure finder) in
        the current world, every filter replayed on it up to ``time`` (clamped to 1..T)."""
        with self.lock:
            self._require()
            if trajectory.steps < 1:
                raise MepfrnnError("the trajectory has no steps")
            self.trajectory = trajectory
            self.driving = False
            self.time = int(min(max(int(time), 1), trajectory.steps))
            self._rebuild_all()
            self._emit_slots()
            self._emit_frame()

    def configure(
        self,
        kind: str,
        *,
        enabled: bool | None = None,
        particles: int | None = None,
        checkpoint: Path | None | str = "",
        resampling: str | None = None,
        ess_threshold: float | None | str = "",
    ) -> None:
        """Change one filter slot (``checkpoint=""`` leaves it as it is). A change rebuilds
        that filter and replays it up to the current time; the other filters keep their
        history."""
        with self.lock:
            if kind not in self.slots:
                raise MepfrnnError(f"unknown filter '{kind}'")
            slot = self.slots[kind]
            new = slot
            if particles is not None:
                low, high, _ = particle_range(kind)
                if not slot.classical:
                    raise MepfrnnError(f"{title(kind)} has no particle-count setting")
                if (
                    isinstance(particles, bool)
                    or not isinstance(particles, (int, float))
                    or not math.isfinite(particles)
                    or int(particles) != particles
                ):
                    raise MepfrnnError(f"{title(kind)} particle count must be a whole number")
                if not low <= particles <= high:
                    raise MepfrnnError(
                        f"{title(kind)} particle count {particles} is outside {low}..{high}"
                    )
                new = new.with_(particles=int(particles))
            if checkpoint != "":
                path = None if checkpoint is None else Path(checkpoint)
                if path is not None:
                    fitting = {c.path for c in self.checkpoint_choices(kind)}
                    if path not in fitting:
                        raise MepfrnnError(
                            f"checkpoint {path.name} is not a {title(kind)} checkpoint for "
                            f"world '{self.world.name if self.world else '?'}'"
                        )
                new = new.with_(checkpoint=path)
            if resampling is not None or ess_threshold != "":
                if not slot.classical:
                    raise MepfrnnError(f"{title(kind)} has no resampling setting")
                if resampling is not None:
                    if resampling not in RESAMPLING_SCHEMES:
                        raise MepfrnnError(
                            f"unknown resampling '{resampling}': use "
                            + " or ".join(RESAMPLING_SCHEMES)
                        )
                    new = new.with_(resampling=resampling)
                if ess_threshold != "":
                    if ess_threshold is not None and not (
                        isinstance(ess_threshold, (int, float))
                        and math.isfinite(ess_threshold)
                        and 0 < ess_threshold <= 1
                    ):
                        raise MepfrnnError(
                            f"the ESS threshold must be in (0, 1], not {ess_threshold}"
                        )
                    new = new.with_(
                        ess_threshold=None if ess_threshold is None else float(ess_threshold)
                    )
            if enabled is not None:
                new = new.with_(enabled=bool(enabled))
            if new.enabled and new.spec is None:
                if self.checkpoint_choices(kind):
                    raise MepfrnnError(
                        f"no {title(kind)} checkpoint was trained on this world: choose one "
                        "trained on another world in its menu, or train one in the Training tab"
                    )
                raise MepfrnnError(
                    f"no {title(kind)} checkpoint fits this world yet: train one in the "
                    "Training tab"
                )
            if new == slot:
                return
            self.slots[kind] = new
            try:
                self._rebuild(kind)
            except MepfrnnError:
                # Back to how it was; if that cannot run either, the slot stays off.
                self.slots[kind] = slot
                try:
                    self._rebuild(kind)
                except MepfrnnError:
                    pass
                self._emit_slots()
                self._emit_frame()
                raise
            self._emit_slots()
            self._emit_frame()

    def set_sim(self, **changes: float | int) -> None:
        """Change the simulation (e.g. ``steps``, ``speed_noise``, ``heading_noise``,
        ``measurement_noise``) and start a new trajectory with it, same seed; the filters are
        rebuilt for it. A value the model refuses raises with the reason, nothing changed."""
        with self.lock:
            world, traj, _ = self._require()
            try:
                sim = SimConfig.model_validate({**self.sim.model_dump(), **changes})
            except ValidationError as error:
                raise MepfrnnError(describe_validation_error(error, "simulation")) from None
            if sim == self.sim:
                return
            trajectory = Trajectory.simulate(world, traj.seed, sim)  # may raise: commit after
            self.sim, self.trajectory, self.time, self.driving = sim, trajectory, 1, False
            self._rebuild_all()
            self._emit_slots()
            self._emit_frame()

    def kidnap(self, seed: int) -> None:
        """Kidnap the object: after the shown step t it is teleported to a random free pose
        (from ``seed``, away from where it is) and goes on from there; the filters are not
        told (the motion of step t + 1 is the move from the new pose) and keep running. Shows
        step t + 1, where the truth has jumped."""
        with self.lock:
            world, traj, t = self._require()
            if t >= traj.steps:
                raise MepfrnnError("this is the last step: step back to kidnap the robot")
            pose = kidnap_pose(world, seed, traj.states[t - 1])
            rest = self.sim.model_copy(update={"steps": traj.steps - t})
            sims = simulate(world, 1, rest, seed=seed, start=torch.as_tensor(pose))
            self.driving = False
            self._continue(
                splice(
                    traj,
                    t,
                    sims.states[0].numpy(),
                    sims.motions[0].numpy(),
                    sims.measurements[0].numpy(),
                    kidnapped=True,
                )
            )

    def drive(self, turn: float) -> None:
        """One step driven by hand from the shown step: turn by ``turn`` radians, then move
        one step ahead (or bump into the wall). The rest of the trajectory is to stay put
        until the next command; the filters follow step by step."""
        with self.lock:
            world, traj, t = self._require()
            if t >= traj.steps:
                raise MepfrnnError(
                    f"the trajectory ends at step {traj.steps}: start a new one to drive on"
                )
            if not math.isfinite(turn):
                raise MepfrnnError("the turn must be a finite angle")
            pose, motion, measurement = commanded_step(
                world,
                self.sim,
                traj.states[t - 1],
                turn,
                seed=(traj.seed * 1_000_003 + t) % MAX_SEED,
            )
            self.driving = True
            self._continue(splice(traj, t, pose[None], motion[None], measurement[None]))

    def _continue(self, trajectory: Trajectory) -> None:
        """Show a trajectory spliced after the shown step, at the next step: tracks that did
        not record past the splice go on, the others are replayed."""
        self.trajectory = trajectory
        for kind, track in list(self.tracks.items()):
            if not track.retarget(trajectory):
                self._rebuild_reporting(kind)
        self.time += 1
        if self.phase is not None:
            self.phase = "predict"
        self._emit_slots()
        self._emit_frame()

    def record_all(self) -> None:
        """Record every enabled filter to the end of the trajectory (for an export)."""
        with self.lock:
            failed = False
            for track in list(self.tracks.values()):
                failed |= not self._advance(track, self.steps)
            if failed:
                self._emit_slots()

    def refresh(self) -> None:
        """Draw the current step again (a view option changed, nothing in the session)."""
        with self.lock:
            self._emit_frame()

    def seek(self, t: int) -> None:
        """Jump to step ``t`` (clamped to 1..steps)."""
        with self.lock:
            t = int(min(max(int(t), 1), self.steps))
            if t == self.time:
                return
            self.time = t
            self._emit_frame()

    def step(self, delta: int = 1) -> bool:
        """Move ``delta`` steps (in phase stepping: ``delta`` phases); False when already at
        the end (or start)."""
        with self.lock:
            if self.phase is not None:
                return self._step_phase(delta)
            before = self.time
            self.seek(self.time + delta)
            return self.time != before

    def set_phase_stepping(self, on: bool) -> None:
        """Phase stepping: Forward and Back go predict -> weight -> resample within a step
        (particle filters drawn in that phase; others as they are after the step)."""
        with self.lock:
            phase = "weight" if on else None
            if phase == self.phase or (on and self.phase is not None):
                return
            self.phase = phase
            self._emit_frame()

    def _step_phase(self, delta: int) -> bool:
        assert self.phase is not None
        index = (self.time - 1) * len(PHASES) + PHASES.index(self.phase) + int(delta)
        index = min(max(index, 0), self.steps * len(PHASES) - 1)
        t, phase = index // len(PHASES) + 1, PHASES[index % len(PHASES)]
        if (t, phase) == (self.time, self.phase):
            return False
        self.time, self.phase = t, phase
        self._emit_frame()
        return True

    def prefetch(self) -> bool:
        """Record one more step of the filter that is furthest behind; False when all are
        complete. Run when idle, so scrubbing forward finds the history ready."""
        with self.lock:
            if self.driving:  # the future is only a placeholder until the next command
                return False
            behind = [t for t in self.tracks.values() if not t.complete]
            if not behind:
                return False
            track = min(behind, key=lambda t: t.horizon)
            if not self._advance(track, track.horizon + 1):
                self._emit_slots()
                self._emit_frame()
            return True

    def refresh_checkpoints(self) -> None:
        """The checkpoint catalog changed: keep valid selections, fill empty ones, drop
        vanished ones."""
        with self.lock:
            if self.world is None:
                return
            changed = False
            for kind, slot in list(self.slots.items()):
                if slot.classical:
                    continue
                choices = [c.path for c in self.checkpoint_choices(kind)]
                if slot.checkpoint is not None and slot.checkpoint in choices:
                    continue
                best = self.native_checkpoint(kind)  # never a foreign one unasked
                if best != slot.checkpoint:
                    self.slots[kind] = slot.with_(
                        checkpoint=best, enabled=slot.enabled and best is not None
                    )
                    if slot.enabled:
                        self._rebuild_reporting(kind)
                    changed = True
            self._emit_slots()
            if changed:
                self._emit_frame()

    # --- internals --------------------------------------------------------------------------

    def _fit_checkpoints_to_world(self) -> None:
        """After a world switch every neural slot runs the new world's own best checkpoint; a
        slot without one is switched off (a checkpoint of another world only on request)."""
        assert self.world is not None
        for kind, slot in list(self.slots.items()):
            if slot.classical:
                continue
            chosen = self.native_checkpoint(kind)
            enabled = slot.enabled and chosen is not None
            if slot.enabled and not enabled:
                if self.checkpoint_choices(kind):
                    self._problem(
                        f"{title(kind)} switched off: no checkpoint was trained on "
                        f"'{self.world.name}' (one trained on another world can be chosen in "
                        "its menu)"
                    )
                else:
                    self._problem(f"{title(kind)} switched off: no checkpoint fits this world")
            self.slots[kind] = slot.with_(checkpoint=chosen, enabled=enabled)

    def _rebuild_all(self) -> None:
        for kind in list(self.slots):
            self._rebuild_reporting(kind)

    def _rebuild_reporting(self, kind: str) -> None:
        try:
            self._rebuild(kind)
        except MepfrnnError as error:
            self._problem(str(error))

    def _advance(self, track: FilterTrack, t: int) -> bool:
        """Advance a track; a filter that raises is switched off and reported, never fatal."""
        try:
            track.advance_to(t)
            return True
        except Exception as error:
            log.exception("filter %s failed while stepping", track.spec)
            self.tracks.pop(track.slot, None)
            self.slots[track.slot] = self.slots[track.slot].with_(enabled=False)
            self._problem(f"{title(track.slot)} failed and was switched off: {error}")
            return False

    def _problem(self, message: str) -> None:
        for listener in list(self.listeners):
            listener.on_problem(self, message)

    def _rebuild(self, kind: str) -> None:
        """(Re)build the track of one slot from its config, replayed to the current time."""
        self.tracks.pop(kind, None)
        slot = self.slots[kind]
        if not slot.enabled or self.world is None or self.trajectory is None:
            return
        spec = slot.spec
        assert spec is not None
        try:
            filt = build_filter(spec, self.world, self.sim, device=self.device)
            if slot.classical and hasattr(filt, "set_resampling"):
                filt.set_resampling(slot.resampling, slot.ess_threshold)
            track = FilterTrack(kind, spec, filt, self.trajectory)
            track.advance_to(self.time)
        except Exception as error:
            self.slots[kind] = slot.with_(enabled=False)
            if not isinstance(error, MepfrnnError):
                log.exception("filter %s failed", spec)
            raise MepfrnnError(f"{title(kind)} could not run: {error}") from None
        # Keep the slot order stable (dict order = slot order).
        self.tracks[kind] = track
        self.tracks = {k: self.tracks[k] for k in self.slots if k in self.tracks}

    def _emit_slots(self) -> None:
        for listener in list(self.listeners):
            listener.on_slots(self)

    def _emit_frame(self) -> None:
        if self.trajectory is None:
            return
        frame = self.frame()
        for listener in list(self.listeners):
            listener.on_frame(self, frame)
