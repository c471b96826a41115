"""Speed of the lab in a real browser: headless Chromium (Debian's, software WebGL) driven by
Playwright, connected to an in-process lab server (issue 12).

The figures, each printed on its own line:

* ``first step``: seconds from ``page.goto`` to the page showing "step 1 / T" (the server
  has built the tab, drawn the first step and the browser has rendered the numbers); the page
  is loaded once the server is warm, as ``mepfrnn serve`` prints its address only then (the
  warm-up time is printed too);
* ``live``: steps per second stepping 1..N with every filter on (PF 200, MKF 50 and each
  neural kind with a checkpoint of the world; prefetch off, so every step runs every filter,
  is drawn, serialised and sent to the browser), the browser's rendering included: the run
  ends when the page shows the last step. Measured twice: first while the neural filters'
  streams compile in the background (from their second step on), then once they are compiled
  (the wait between the two is printed);
* ``live, PF 100 000``: the same with the PF at 100 000 particles;
* ``first step, warm browser``: the same for a second page load in the same browser (its HTTP,
  code and GPU shader caches warm, as for a lecturer who opened the lab before), measured
  after the live runs;
* ``connected`` and ``tab built``, parts of ``first step``: seconds from ``page.goto`` to the
  page's websocket reaching the server (viser's client has loaded), and to the server having
  built the tab (GUI, filters, the first step drawn and sent, the extension panels);
* ``empty viser page``: the floor under ``first step`` on this machine: seconds from
  ``page.goto`` to a bare viser server's page showing one line of text that it sends on
  connect, measured twice in the same run: as the first page of a freshly launched browser of
  its own (the floor under the cold ``first step``), and in the lab's browser after the lab
  (the browser's processes warm, the new server's origin not cached).

    .venv/bin/python benchmarks/bench_browser.py [--world world27] [--steps 60] [--json]

Needs Chromium at /usr/bin/chromium (``scripts/install-browser.sh``) and Playwright.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "tests"))

from lab_client import wait_for  # noqa: E402

from mepfrnn.lab.server import Lab, LabConfig  # noqa: E402
from mepfrnn.models.fused import wait_for_warmups  # noqa: E402

CHROMIUM = Path("/usr/bin/chromium")
ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--no-first-run", "--disable-sync"]


def _shows_step(page, t: int, steps: int) -> None:  # type: ignore[no-untyped-def]
    page.wait_for_function(
        f"() => /step\\s*{t}\\s*\\/\\s*{steps}\\b/.test(document.body.innerText)",
        timeout=120_000,
        polling=20,
    )


def _live(page, tab, steps: int) -> float:  # type: ignore[no-untyped-def]
    """Steps per second over steps 2..steps+1, computed and drawn live, as the page shows."""
    session = tab.session
    with session.lock:
        session.new_trajectory(session.trajectory.seed)  # nothing recorded ahead
    _shows_step(page, 1, session.steps)
    start = time.perf_counter()
    for _ in range(steps):
        session.step(+1)
    _shows_step(page, steps + 1, session.steps)
    return steps / (time.perf_counter() - start)


def _launch(playwright, profile: Path):  # type: ignore[no-untyped-def]
    """A freshly launched headless Chromium with its own new profile, left idle a moment (as
    a browser the user started before typing the address) so its start-up is not timed."""
    context = playwright.chromium.launch_persistent_context(
        str(profile),
        executable_path=str(CHROMIUM),
        headless=True,
        args=ARGS,
        viewport={"width": 1600, "height": 1000},
    )
    time.sleep(2.0)
    return context


def _empty_page(context) -> float:  # type: ignore[no-untyped-def]
    """Seconds until a bare viser server's page shows the one line it sends on connect."""
    import viser

    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    server.on_client_connect(lambda client: client.gui.add_markdown("step 1 / 1"))
    try:
        page = context.new_page()
        start = time.perf_counter()
        page.goto(f"http://127.0.0.1:{server.get_port()}/", timeout=120_000)
        _shows_step(page, 1, 1)
        return time.perf_counter() - start
    finally:
        server.stop()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--world", default="world27")
    parser.add_argument("--steps", type=int, default=60)
    parser.add_argument("--checkpoints", type=Path, default=ROOT / "checkpoints")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    from playwright.sync_api import sync_playwright

    results: dict[str, float] = {}
    with tempfile.TemporaryDirectory() as tmp:
        started = time.perf_counter()
        lab = Lab(
            LabConfig(
                port=0,
                checkpoints_dir=args.checkpoints,
                logs_dir=Path(tmp) / "logs",
                default_world=args.world,
                prefetch=False,
            )
        )
        try:
            with sync_playwright() as playwright:
                # As ``mepfrnn serve``, which prints the address once the server is warm.
                lab.warm.wait(120)
                results["server_warm_up_s"] = time.perf_counter() - started
                fresh = _launch(playwright, Path(tmp) / "empty-profile")
                results["empty_viser_page_cold_s"] = _empty_page(fresh)
                fresh.close()
                context = _launch(playwright, Path(tmp) / "profile")
                page = context.new_page()
                connected: list[float] = []
                lab.server.on_client_connect(lambda _: connected.append(time.perf_counter()))
                start = time.perf_counter()
                page.goto(f"http://127.0.0.1:{lab.port}/", timeout=120_000)
                wait_for(lambda: lab.tabs, timeout=120, interval=0.005)
                results["tab_built_s"] = time.perf_counter() - start
                results["connected_s"] = connected[0] - start
                tab = next(iter(lab.tabs.values()))
                _shows_step(page, 1, tab.session.steps)
                results["first_step_s"] = time.perf_counter() - start
                names = [t.label for t in tab.session.tracks.values()]
                # The neural filters' streams compile in the background from their second
                # step on (mepfrnn.models.fused.stream_function): live once while they do,
                # then in the steady state after it.
                results["live_compiling_steps_per_s"] = _live(page, tab, args.steps)
                results["stream_compile_wait_s"] = wait_for_warmups()
                results["live_steps_per_s"] = _live(page, tab, args.steps)
                with tab.session.lock:
                    tab.controls.slots["pf"].particles.value = 100_000
                results["live_pf100k_steps_per_s"] = _live(page, tab, args.steps)
                page.close()
                page = context.new_page()
                start = time.perf_counter()
                page.goto(f"http://127.0.0.1:{lab.port}/", timeout=120_000)
                _shows_step(page, 1, tab.session.steps)
                results["first_step_warm_s"] = time.perf_counter() - start
                page.close()
                results["empty_viser_page_s"] = _empty_page(context)
                context.close()
        finally:
            lab.stop()
    if args.json:
        print(json.dumps({"world": args.world, "filters": names, **results}))
        return
    print(f"filters on {args.world}: {', '.join(names)}")
    print(f"server warm {results['server_warm_up_s']:.2f} s after it started")
    print(
        f"first step {results['first_step_s']:.2f} s after page load (target <= 2 s; "
        f"connected after {results['connected_s']:.2f} s, tab built after "
        f"{results['tab_built_s']:.2f} s; an empty viser page shows its text after "
        f"{results['empty_viser_page_cold_s']:.2f} s as a fresh browser's first page, "
        f"{results['empty_viser_page_s']:.2f} s in the lab's browser after the lab)"
    )
    warm = results["first_step_warm_s"]
    print(f"first step {warm:.2f} s after a second page load (warm browser)")
    print(
        f"live {results['live_compiling_steps_per_s']:.1f} steps/s while the neural streams "
        f"compile in the background (done {results['stream_compile_wait_s']:.1f} s after "
        "that run; MEPFRNN_COMPILE=0: no compile, eager throughout)"
    )
    print(f"live {results['live_steps_per_s']:.1f} steps/s (target >= 30)")
    print(f"live, PF 100 000: {results['live_pf100k_steps_per_s']:.1f} steps/s (target >= 10)")


if __name__ == "__main__":
    main()
