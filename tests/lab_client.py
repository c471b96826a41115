"""The lab in-process for tests and benchmarks: a browser-less viser client, a lab on copied
worlds, and a client's tab.

:class:`HeadlessClient` opens the same websocket a browser opens, announces a camera (which is
when viser considers a client connected and the lab builds its tab) and then drains whatever
the server sends, so the server does exactly the work it does for a real browser, serialisation
and sending included. :func:`running_lab` starts a lab on private copies of the shipped worlds;
:func:`open_tab` and :func:`headless_tab` connect a client to it and find the tab it got.
"""

from __future__ import annotations

import asyncio
import shutil
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import msgspec
import torch
import viser
import websockets
from viser import _messages

from mepfrnn.lab.server import Lab, LabConfig
from mepfrnn.lab.tab import Tab
from mepfrnn.ssm import SimConfig
from mepfrnn.world import WORLDS_DIR, World


class HeadlessClient:
    """Connect to a viser server at ``host:port`` from a background thread."""

    def __init__(self, host: str, port: int, width: int = 1280, height: int = 720) -> None:
        self.url = f"ws://{host}:{port}"
        self.width, self.height = width, height
        self.bytes_received = 0
        self.frames_received = 0
        self._connected = threading.Event()
        self._stop = threading.Event()
        self._error: BaseException | None = None
        self._thread = threading.Thread(target=self._run, name="headless-client", daemon=True)
        self._thread.start()
        if not self._connected.wait(15):
            raise RuntimeError(f"could not connect to {self.url}: {self._error}")

    def _camera_message(self) -> bytes:
        message = _messages.ViewerCameraMessage(
            wxyz=(1.0, 0.0, 0.0, 0.0),
            position=(0.0, 0.0, 10.0),
            fov=1.3,
            near=0.01,
            far=1000.0,
            image_height=self.height,
            image_width=self.width,
            look_at=(0.0, 0.0, 0.0),
            up_direction=(0.0, 0.0, 1.0),
        )
        return msgspec.msgpack.encode(message.as_serializable_dict())

    def _run(self) -> None:
        try:
            asyncio.run(self._main())
        except BaseException as error:  # reported by the constructor or ignored on close
            self._error = error
            self._connected.set() if not self._connected.is_set() else None

    async def _main(self) -> None:
        async with websockets.connect(
            self.url,
            subprotocols=[websockets.Subprotocol(f"viser-v{viser.__version__}")],
            max_size=None,
            compression=None,
        ) as ws:
            await ws.send(self._camera_message())
            self._connected.set()
            while not self._stop.is_set():
                for message in self.outgoing():
                    await ws.send(message)
                try:
                    raw = await asyncio.wait_for(ws.recv(), 0.02)
                except asyncio.TimeoutError:
                    continue
                self.frames_received += 1
                self.bytes_received += len(raw)
                self.on_frame(raw)

    def on_frame(self, raw: bytes) -> None:
        """Called with every frame the server sends (subclasses decode what they need)."""

    def outgoing(self) -> list[bytes]:
        """Messages to send to the server now (subclasses queue GUI events here)."""
        return []

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5)

    def __enter__(self) -> HeadlessClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def wait_for(
    predicate: Callable[[], object], timeout: float = 15.0, interval: float = 0.02
) -> bool:
    """Poll ``predicate()`` until true or ``timeout`` seconds pass; returns its last value."""
    deadline = time.monotonic() + timeout
    while True:
        if predicate():
            return True
        if time.monotonic() > deadline:
            return bool(predicate())
        time.sleep(interval)


@contextmanager
def running_lab(root: Path, **config: Any) -> Iterator[Lab]:
    """A lab on a free 127.0.0.1 port over private copies of the shipped worlds
    (``root/worlds``), its checkpoints, logs and data under ``root``, world10 first and the
    catalogs polled every 0.2 s; ``config`` overrides any :class:`LabConfig` field. Stopped on
    leaving."""
    shutil.copytree(WORLDS_DIR, root / "worlds")
    defaults: dict[str, Any] = {
        "port": 0,
        "worlds_dir": root / "worlds",
        "checkpoints_dir": root / "checkpoints",
        "logs_dir": root / "logs",
        "data_dir": root / "data",
        "default_world": "world10",
        "poll_interval": 0.2,
    }
    lab = Lab(LabConfig(**{**defaults, **config}))
    try:
        yield lab
    finally:
        lab.stop()


@dataclass
class Browser:
    """A headless client on a lab and the tab the lab built for it."""

    client: HeadlessClient
    tab: Tab


def open_tab(lab: Lab) -> Browser:
    """Connect a :class:`HeadlessClient` to ``lab``; once its tab has drawn its first step."""
    before = set(lab.tabs)
    client = HeadlessClient("127.0.0.1", lab.port)
    assert wait_for(lambda: set(lab.tabs) - before), "the lab built no tab for the client"
    tab = lab.tabs[(set(lab.tabs) - before).pop()]
    assert wait_for(lambda: tab.frames_drawn > 0)
    return Browser(client, tab)


@contextmanager
def headless_tab(lab: Lab) -> Iterator[Browser]:
    """:func:`open_tab` with the idle prefetcher off (tests count filter steps; it would add
    some); on leaving, the client is closed and the lab has dropped its tab."""
    b = open_tab(lab)
    b.tab.player.prefetch = False
    try:
        yield b
    finally:
        b.client.close()
        wait_for(lambda: b.tab.client.client_id not in lab.tabs)


def untrained_checkpoint(
    directory: Path, kind: str, world: World, sim: SimConfig | None = None
) -> Path:
    """Write a freshly initialised (untrained) model of ``kind`` as a checkpoint, so tests and
    benchmarks can drive the neural filters through the ordinary checkpoint path before any
    training has happened. Its "validation" metrics are measured on 8 fresh trajectories."""
    from mepfrnn.checkpoint import (
        BestMetrics,
        DataSizes,
        Manifest,
        save_checkpoint,
    )
    from mepfrnn.metrics import fse, mse_c
    from mepfrnn.models import build_model
    from mepfrnn.simulate import simulate

    sim = sim or SimConfig()
    torch.manual_seed(0)
    model = build_model(kind, world, sim).eval()
    val = simulate(world, 8, sim, seed=2)
    with torch.no_grad():
        estimates = model(val.motions, val.measurements).estimates
    val_mse = float(mse_c(estimates, val.states).mean())
    val_fse = float(fse(estimates, val.states).mean())
    manifest = Manifest.for_model(
        model,
        world,
        sim,
        data=DataSizes(train=0, val=0),
        epochs=0,
        best=BestMetrics(val_mse_c=val_mse, val_fse=val_fse, epoch=0),
    )
    directory.mkdir(parents=True, exist_ok=True)
    save_checkpoint(directory, model, manifest)
    return directory
