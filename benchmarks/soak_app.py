"""Soak test of the lab server: memory under long use and under many tabs coming and going.

``mepfrnn serve`` runs as its own process (so its resident memory is the server's alone). Then:

1. **idle**: its memory after start, before any tab;
2. **warm**: one tab opened, stepped 150 times and closed (loads what every tab shares once:
   the checkpoints' weights, the compiled particle steps, the range tables of the world);
3. **soak**: ``--steppers`` browser-like clients (the websocket a browser opens) press
   Forward about 20 times a second for ``--minutes`` minutes, and New trajectory every 100 steps;
4. **churn**: ``--churn`` clients connect at once, each waits for its tab, then all leave;
5. **after**: memory once every tab has closed (after a short settle).

It prints memory before, peak and after, and whether the memory of the closed tabs came back:
``after`` within ``--tolerance`` (20 %) of ``warm``; the ratio to the cold ``idle`` is shown too.

    .venv/bin/python benchmarks/soak_app.py [--minutes 10] [--steppers 3] [--churn 30]
"""

from __future__ import annotations

import argparse
import re
import subprocess
import sys
import threading
import time
from pathlib import Path

import msgspec
import zstandard
from viser import _messages

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "tests"))  # the browser-less client lives with the tests

from lab_client import HeadlessClient  # noqa: E402

FORWARD, NEW = "Forward ▶", "New trajectory"
#: The warm-up tab steps this much (every filter built, compiled and run, a new trajectory).
WARM_PRESSES = 150
#: Seconds to let the server notice closed tabs and free them before reading its memory.
SETTLE_S = 25.0


class ClickingClient(HeadlessClient):
    """A headless client that learns the GUI buttons it is sent and can press them."""

    def __init__(self, host: str, port: int) -> None:
        self.buttons: dict[str, tuple[str, object]] = {}  # label -> (uuid, value it sends)
        self._outbox: list[bytes] = []
        self._outbox_lock = threading.Lock()
        self._zstd = zstandard.ZstdDecompressor()
        super().__init__(host, port)

    def on_frame(self, raw: bytes) -> None:
        size = int.from_bytes(raw[8:16], "little")
        payload = msgspec.msgpack.decode(self._zstd.decompress(raw[16 : 16 + size]))
        for message in payload.get("messages", ()):
            if message.get("type") == "GuiButtonMessage":
                self.buttons[message["props"]["label"]] = (message["uuid"], True)
            elif message.get("type") == "GuiButtonGroupMessage":  # a group sends the option
                for option in message["props"]["options"]:
                    self.buttons[option] = (message["uuid"], option)

    def press(self, label: str) -> bool:
        if label not in self.buttons:
            return False
        uuid, value = self.buttons[label]
        message = _messages.GuiUpdateMessage(uuid, {"value": value})
        with self._outbox_lock:
            self._outbox.append(msgspec.msgpack.encode(message.as_serializable_dict()))
        return True

    def outgoing(self) -> list[bytes]:
        with self._outbox_lock:
            out, self._outbox = self._outbox, []
        return out


def rss_mb(pid: int) -> float:
    """Resident memory of a process in MiB (Linux /proc)."""
    text = Path(f"/proc/{pid}/status").read_text()
    return int(re.search(r"VmRSS:\s+(\d+) kB", text).group(1)) / 1024


def start_server(world: str) -> tuple[subprocess.Popen[str], int]:
    process = subprocess.Popen(
        [sys.executable, "-m", "mepfrnn", "serve", "--port", "0", "--world", world],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    assert process.stdout is not None
    for line in process.stdout:
        match = re.search(r"lab: http://[\d.]+:(\d+)", line)
        if match:
            threading.Thread(target=process.stdout.read, daemon=True).start()  # keep draining
            return process, int(match.group(1))
    raise RuntimeError("the server exited before printing its URL")


def wait_tab(client: ClickingClient, timeout: float = 60.0) -> None:
    deadline = time.monotonic() + timeout
    while FORWARD not in client.buttons:
        if time.monotonic() > deadline:
            raise RuntimeError("a tab never showed its controls")
        time.sleep(0.05)


def settle(pid: int, seconds: float) -> float:
    """Memory after ``seconds`` without clients (the lowest of the last readings)."""
    readings = []
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        readings.append(rss_mb(pid))
        time.sleep(0.5)
    return min(readings[-4:])


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--world", default="world10")
    parser.add_argument("--minutes", type=float, default=10.0, help="soak duration (10)")
    parser.add_argument("--steppers", type=int, default=3, help="clients stepping (3)")
    parser.add_argument("--churn", type=int, default=30, help="clients connecting at once (30)")
    parser.add_argument("--tolerance", type=float, default=0.2, help="allowed growth (0.2)")
    args = parser.parse_args()

    process, port = start_server(args.world)
    peak = 0.0
    try:
        idle = settle(process.pid, 3.0)
        with ClickingClient("127.0.0.1", port) as first:
            wait_tab(first)
            for i in range(WARM_PRESSES):
                first.press(NEW if i % 100 == 99 else FORWARD)
                time.sleep(0.05)
        warm = settle(process.pid, SETTLE_S)
        print(f"idle {idle:.0f} MiB, warm (one tab opened and closed) {warm:.0f} MiB", flush=True)

        steppers = [ClickingClient("127.0.0.1", port) for _ in range(args.steppers)]
        for client in steppers:
            wait_tab(client)
        steps, end = 0, time.monotonic() + args.minutes * 60
        next_report = time.monotonic() + 60
        while time.monotonic() < end:
            for client in steppers:
                client.press(NEW if steps % 100 == 99 else FORWARD)
            steps += 1
            time.sleep(0.05)
            peak = max(peak, rss_mb(process.pid))
            if time.monotonic() > next_report:
                print(f"  soak: {steps} presses per client, {rss_mb(process.pid):.0f} MiB")
                next_report += 60
        for client in steppers:
            client.close()
        after_soak = settle(process.pid, SETTLE_S)

        churn = [ClickingClient("127.0.0.1", port) for _ in range(args.churn)]
        for client in churn:
            wait_tab(client, timeout=180)
            peak = max(peak, rss_mb(process.pid))
        for client in churn:
            client.close()
        after = settle(process.pid, SETTLE_S)
    finally:
        process.terminate()
        process.wait(timeout=30)

    ok = after <= warm * (1 + args.tolerance)
    print(f"soak: {args.steppers} clients x {args.minutes:g} min ({steps} presses each), then")
    print(f"churn: {args.churn} clients connecting and leaving, on {args.world}")
    print(f"  idle (no tab yet)        {idle:7.0f} MiB")
    print(f"  warm (one tab, closed)   {warm:7.0f} MiB")
    print(f"  peak                     {peak:7.0f} MiB")
    print(f"  after the soak clients   {after_soak:7.0f} MiB")
    print(
        f"  after every tab closed   {after:7.0f} MiB  ({after / warm:.2f} x warm, "
        f"{after / idle:.2f} x idle)"
    )
    print(f"  tabs' memory returned within {args.tolerance:.0%} of warm: {'yes' if ok else 'NO'}")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
