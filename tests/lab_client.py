"""A browser-less viser client for tests and benchmarks.

It opens the same websocket a browser opens, announces a camera (which is when viser considers
a client connected and the lab builds its tab) and then drains whatever the server sends, so
the server does exactly the work it does for a real browser, serialisation and sending
included.
"""

from __future__ import annotations

import asyncio
import threading
import time
from collections.abc import Callable
from pathlib import Path

import msgspec
import torch
import viser
import websockets
from viser import _messages

from mepfrnn.ssm import SimConfig
from mepfrnn.world import World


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
