"""``mepfrnn serve``: the viser lab in the browser, every filter live, with background training.

``mepfrnn serve [--host 127.0.0.1] [--port 8080] [--checkpoints checkpoints] [--worlds worlds]``
prints the URL and serves until Ctrl-C (or SIGTERM). Stopping terminates any training jobs the
server started: they get SIGTERM, stop cleanly, and the best checkpoint each already wrote stays
valid (start them again with ``mepfrnn train --resume`` to continue).
"""

from __future__ import annotations

import argparse
import ipaddress
import signal
import socket
import sys
import threading
from pathlib import Path
from types import FrameType

from mepfrnn.errors import MepfrnnError
from mepfrnn.paths import shipped, work_path

LOOPBACK = ("127.0.0.1", "localhost", "::1")


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "serve", help="start the viser lab (web app)", description=__doc__.splitlines()[0]
    )
    parser.add_argument(
        "--host",
        default="127.0.0.1",
        help="address to bind (default 127.0.0.1; 0.0.0.0 exposes it to the network)",
    )
    parser.add_argument(
        "--port",
        type=int,
        default=8080,
        help="port (default 8080; the next free one when taken; 0: any)",
    )
    parser.add_argument(
        "--checkpoints",
        type=Path,
        default=None,
        help="checkpoint folder offered in the app and written by its training jobs (default: "
        "./checkpoints, plus the shipped checkpoints, read-only)",
    )
    parser.add_argument(
        "--worlds",
        type=Path,
        default=None,
        help="world folder offered in the app and written by uploads and the editor (default: "
        "./worlds, plus the shipped worlds, read-only)",
    )
    parser.add_argument("--world", default=None, help="world a new tab starts with")
    parser.set_defaults(func=serve)


def bindable_host(host: str) -> str:
    """``host`` when this machine can bind it: ``localhost`` or an IP address literal that a
    socket here binds (no name lookups, which can hang on a closed network); anything else is
    one line instead of a server that waits forever."""
    try:
        address = ipaddress.ip_address(host)
    except ValueError:
        if host == "localhost":
            return host
        raise MepfrnnError(
            f"--host '{host}' is not an IP address (use e.g. 127.0.0.1, ::1 or 0.0.0.0)"
        ) from None
    family = socket.AF_INET6 if address.version == 6 else socket.AF_INET
    with socket.socket(family, socket.SOCK_STREAM) as probe:
        try:
            probe.bind((host, 0))
        except OSError as error:
            raise MepfrnnError(f"--host {host} cannot be bound here: {error.strerror}") from None
    return host


def serve(args: argparse.Namespace) -> int:
    bindable_host(args.host)
    if not 0 <= args.port <= 65535:
        raise MepfrnnError(f"--port {args.port} is not a port number (0..65535)")
    if args.checkpoints is not None and args.checkpoints.exists() and not args.checkpoints.is_dir():
        raise MepfrnnError(f"--checkpoints {args.checkpoints} is not a folder")
    # The lab's filters take many small per-step ops, where threads only add overhead. A
    # process-wide setting, so it belongs to the process that serves, not to the Lab object.
    import torch

    from mepfrnn.lab.server import Lab, LabConfig  # pulls in viser: import only when serving
    from mepfrnn.memory import limit_malloc_arenas
    from mepfrnn.models.fused import compiling

    torch.set_num_threads(1)
    limit_malloc_arenas()  # a long-lived server: closed tabs' memory must come back

    # mepfrnn.paths: yours under the work root (written), the shipped ones beside (read-only).
    config = LabConfig(
        host=args.host,
        port=args.port,
        worlds_dir=args.worlds or work_path("worlds"),
        checkpoints_dir=args.checkpoints or work_path("checkpoints"),
        read_only_worlds=() if args.worlds else (shipped("worlds"),),
        read_only_checkpoints=() if args.checkpoints else (shipped("checkpoints"),),
        logs_dir=work_path("runs", "lab-jobs"),
        data_dir=work_path("data"),
    )
    if args.world:
        config.default_world = args.world
    lab = Lab(config)
    if args.world and args.world not in lab.worlds.names():
        lab.stop()
        raise MepfrnnError(f"--world '{args.world}' is not in {config.worlds_dir}")
    stop = threading.Event()

    def on_signal(signum: int, frame: FrameType | None) -> None:
        stop.set()

    previous = {sig: signal.signal(sig, on_signal) for sig in (signal.SIGINT, signal.SIGTERM)}
    if args.host not in LOOPBACK:
        print(
            f"warning: serving on {args.host}: anyone who can reach this machine can use "
            "the lab and start training jobs",
            file=sys.stderr,
        )
    lab.warm.wait(60)  # the address is printed once a first tab will open fast
    print(f"mePFRNN lab: {lab.url}  (Ctrl-C stops; running training jobs are ended)", flush=True)
    try:
        while not stop.wait(0.5):
            pass
    except KeyboardInterrupt:
        pass
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
        running = len(lab.jobs.running())
        if running:
            print(f"stopping {running} training job(s)...", file=sys.stderr, flush=True)
        lab.stop()
    if compiling():  # the process exits once the compile in progress is done
        print(
            "waiting for the neural filters' background compile to finish...",
            file=sys.stderr,
            flush=True,
        )
    print("mePFRNN lab stopped", flush=True)
    return 0
