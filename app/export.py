"""Export from a tab: the run as CSV (truth, every enabled filter's estimate and error per
step) and the shown step as a PNG rendered by the browser itself."""

from __future__ import annotations

import csv
import io
from collections.abc import Callable

import imageio.v3 as iio
import numpy as np
import viser

from mepfrnn.errors import MepfrnnError
from mepfrnn.lab.session import Session


def run_csv(session: Session) -> str:
    """The whole run of the shown trajectory as CSV: per step the true pose, and per enabled
    filter its estimate (x, y, heading) and xy error. Every filter is recorded to the end
    first."""
    with session.lock:
        session.record_all()
        trajectory = session.trajectory
        if trajectory is None or session.world is None:
            raise MepfrnnError("no trajectory to export")
        tracks = dict(session.tracks)
        header = ["step", "true_x", "true_y", "true_heading"]
        for track in tracks.values():
            name = track.label.replace(" ", "")
            header += [f"{name}_x", f"{name}_y", f"{name}_heading", f"{name}_error"]
        out = io.StringIO()
        writer = csv.writer(out, lineterminator="\n")
        writer.writerow([f"# world {session.world.name}, seed {trajectory.seed}"])
        writer.writerow(header)
        errors = {kind: track.errors(trajectory.steps) for kind, track in tracks.items()}
        for i in range(trajectory.steps):
            row = [i + 1, *(f"{v:.6f}" for v in trajectory.states[i])]
            for kind, track in tracks.items():
                row += [f"{v:.6f}" for v in track.estimates[i]]
                row.append(f"{errors[kind][i]:.6f}")
            writer.writerow(row)
        return out.getvalue()


class ExportControls:
    """The Export folder of the Lab tab."""

    def __init__(
        self,
        gui: viser.GuiApi,
        client: viser.ClientHandle,
        session: Session,
        guarded: Callable[[Callable[[], object]], object],
    ) -> None:
        self.client, self.session = client, session
        with gui.add_folder("Export", expand_by_default=False):
            self.csv = gui.add_button("Run as CSV", icon=viser.Icon.FILE_SPREADSHEET)
            self.png = gui.add_button("Step as PNG", icon=viser.Icon.PHOTO)
        self.csv.on_click(lambda _: guarded(self.send_csv))
        self.png.on_click(lambda _: guarded(self.send_png))

    def _name(self, suffix: str) -> str:
        s = self.session
        world = s.world.name if s.world else "world"
        seed = s.trajectory.seed if s.trajectory else 0
        step = f"-step{s.time}" if suffix == "png" else ""
        return f"{world}-seed{seed}{step}.{suffix}"

    def send_csv(self) -> str:
        text = run_csv(self.session)
        self.client.send_file_download(self._name("csv"), text.encode(), save_immediately=True)
        return text

    def send_png(self, width: int = 1280, height: int = 720) -> bytes:
        try:
            image = self.client.get_render(height, width, transport_format="png", timeout=15.0)
        except Exception as error:  # no browser answered (a closed tab, a headless client)
            raise MepfrnnError(f"the browser sent no picture: {error}") from None
        data = iio.imwrite("<bytes>", np.asarray(image), extension=".png")
        self.client.send_file_download(self._name("png"), data, save_immediately=True)
        return data
