"""The mePFRNN lab: a viser web app showing every filter live, with background training.

Start it with ``mepfrnn serve`` or in-process::

    from mepfrnn.lab import Lab, LabConfig
    lab = Lab(LabConfig(port=8080))
    print(lab.url)

Modules, one job each: ``server`` (the viser server and shared state), ``tab`` (one browser
tab wired up), ``session`` (a tab's state, no viser), ``history`` (recorded filter runs),
``scene`` and ``geometry`` (drawing), ``controls`` (Lab GUI), ``plots`` (uPlot charts),
``training`` and ``training_panel`` (background jobs and their GUI), ``playback`` (the clock),
``catalog`` (world files and checkpoints), ``config`` (the server's options) and ``panels``
(the hook for extra panels, and the narrow context they get). The browser-less client for tests
and benchmarks is ``tests/lab_client.py``, outside the package.
"""

from mepfrnn.lab.server import Lab, LabConfig

__all__ = ["Lab", "LabConfig"]
