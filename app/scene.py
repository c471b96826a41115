"""Drawing one tab's 3D scene: the static world and, per frame, the truth and every filter.

Scene tree (names are stable, so tests and extension panels can find nodes)::

    /world/floor  /world/grid  /world/obstacles  /world/beacons  /world/border
    /truth/path   /truth/pose (a frame with /halo and /body arrow meshes)
    /filters/<kind>/cloud     batched arrow glyphs, one per particle: heading as orientation,
                              size by weight relative to uniform, shade (the filter's colour
                              faded toward the floor's) by weight relative to the heaviest
    /filters/<kind>/estimate  oriented arrow marker in the filter's colour (with a white halo)
    /filters/<kind>/path      estimated trajectory as a line

The caller wraps :meth:`SceneView.draw` in ``client.atomic()`` so a step arrives as one batch.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import viser

from mepfrnn.explain import likelihood_map
from mepfrnn.filters.pf import DEFAULT_PARTICLES, likelihood_sigma
from mepfrnn.kinds import Color
from mepfrnn.lab.geometry import (
    ARROW_FACES,
    ARROW_VERTICES,
    DIAMOND_FACES,
    DIAMOND_VERTICES,
    block_mesh,
    floor_mesh,
    grid_lines,
    polyline_segments,
    rectangle_outline,
    yaw_wxyz,
)
from mepfrnn.lab.session import FilterFrame, Frame
from mepfrnn.ssm import RangeLikelihood
from mepfrnn.world import World

WALL_HEIGHT = 0.35
FLOOR_COLOR = (246, 244, 238)
WALL_COLOR = (72, 82, 99)
GRID_COLOR = (222, 220, 212)
BORDER_COLOR = (40, 44, 52)
BEACON_COLOR = (241, 196, 15)
TRUTH_COLOR = (25, 25, 25)
HALO_COLOR = (255, 255, 255)
MEASURE_COLOR = (214, 48, 49)
#: The heat map shows the likelihood the PF (200) weights with, on a grid of 4 x 4 points per cell.
HEAT_LIKELIHOOD = RangeLikelihood(likelihood_sigma(DEFAULT_PARTICLES))
HEAT_PER_CELL = 4


@dataclass(frozen=True)
class Style:
    """Sizes in world units, scaled with the world so big maps stay readable."""

    unit: float = 1.0

    @classmethod
    def for_world(cls, world: World) -> Style:
        return cls.for_size(world.width, world.height)

    @classmethod
    def for_size(cls, width: int, height: int) -> Style:
        return cls(unit=max(1.0, max(width, height) / 30.0))

    @property
    def particle(self) -> float:
        return 0.24 * self.unit

    @property
    def marker(self) -> float:
        return 0.6 * self.unit

    @property
    def line(self) -> float:
        return 0.045 * self.unit

    @property
    def beacon(self) -> float:
        return 0.2 * self.unit


#: Clouds larger than this are drawn thinned (see :func:`drawn_particles`).
MAX_DRAWN_PARTICLES = 5000


def drawn_stride(count: int) -> int:
    """A cloud of ``count`` particles draws every n-th one: all up to
    :data:`MAX_DRAWN_PARTICLES` (n = 1), else a fixed stride, so the drawing does not flicker
    between redraws. 100 000 arrows on a map are one solid blob and cost the browser seconds
    per step; 5 000 show the same shape. The filter itself and its numbers use every particle."""
    return max(1, -(-count // MAX_DRAWN_PARTICLES))


def shaded(colors: Color | np.ndarray, alpha: np.ndarray) -> np.ndarray:
    """``colors`` (one RGB 0-255, or (N, 3)) as seen at opacity ``alpha`` (N,) over the floor,
    as opaque colours (N, 3) uint8: how the scene shows a glyph's weight.

    Why not viser's per-instance opacities: its client (1.1) builds a batched mesh's material
    from the opacity array itself, so every new array rebuilds the material and the whole
    instanced mesh, and a frame drawn between the old mesh's disposal and the new one's mount
    draws it without its instance-index attribute (GL_INVALID_OPERATION in the console, and a
    rebuild per step). Colours update in place."""
    a = np.clip(np.asarray(alpha, dtype=np.float64), 0.0, 1.0)[:, None]
    c = np.broadcast_to(np.asarray(colors, dtype=np.float64), (len(a), 3))
    return np.rint(a * c + (1.0 - a) * np.asarray(FLOOR_COLOR, np.float64)).astype(np.uint8)


def weight_glyphs(weights: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-particle glyph scale and opacity (drawn as :func:`shaded` colours) from normalised
    weights (K,).

    Size grows with the weight relative to uniform (K * w: 1 for a uniform cloud, up to 4x
    drawn 1.8x as large, negligible ones 0.55x); opacity is the weight relative to the heaviest
    particle (square-root, floor 0.15) so a collapsed cloud shows its survivors clearly.
    """
    w = np.clip(np.nan_to_num(np.asarray(weights, dtype=np.float64)), 0.0, None)
    k = max(len(w), 1)
    total = w.sum()
    w = w / total if total > 0 else np.full_like(w, 1.0 / k)
    relative = np.clip(k * w, 0.0, 4.0)
    scale = 0.55 + 0.625 * np.sqrt(relative)
    top = w.max() if len(w) else 1.0
    opacity = 0.15 + 0.85 * np.sqrt(w / top if top > 0 else np.ones_like(w))
    return scale.astype(np.float32), opacity.astype(np.float32)


@dataclass
class Layers:
    """What the scene shows (the Lab tab's Show folder): estimated paths, particle clouds and
    estimate markers separately, and the trail: the last ``trail`` steps of every path (0:
    the whole path so far)."""

    paths: bool = True
    clouds: bool = True
    estimates: bool = True
    trail: int = 0

    def trail_of(self, path: np.ndarray) -> np.ndarray:
        """The part of a path (n, 2) the trail shows: its last ``trail`` + 1 points."""
        return path if self.trail <= 0 else path[-(self.trail + 1) :]


class _Marker:
    """An oriented arrow with a white halo: one frame node moved per step."""

    def __init__(
        self, scene: viser.SceneApi, name: str, color: tuple[int, int, int], size: float, z: float
    ) -> None:
        self.frame = scene.add_frame(name, show_axes=False, position=(0.0, 0.0, z))
        self.z = z
        scene.add_mesh_simple(
            f"{name}/halo",
            ARROW_VERTICES * (size * 1.35),
            ARROW_FACES,
            color=HALO_COLOR,
            side="double",
            flat_shading=True,
            cast_shadow=False,
            receive_shadow=False,
            position=(-0.05 * size, 0.0, -0.002),
        )
        scene.add_mesh_simple(
            f"{name}/body",
            ARROW_VERTICES * size,
            ARROW_FACES,
            color=color,
            side="double",
            flat_shading=True,
            cast_shadow=False,
            receive_shadow=False,
        )

    def move(self, pose: np.ndarray) -> None:
        self.frame.position = (float(pose[0]), float(pose[1]), self.z)
        self.frame.wxyz = yaw_wxyz(float(pose[2]))

    def remove(self) -> None:
        self.frame.remove()


class _FilterNodes:
    """The nodes of one filter: cloud (made on first draw, resized in place), marker and path."""

    def __init__(
        self,
        scene: viser.SceneApi,
        kind: str,
        color: tuple[int, int, int],
        style: Style,
        layer: int,
    ) -> None:
        self.scene, self.kind, self.color, self.style = scene, kind, color, style
        self.z = WALL_HEIGHT + 0.03 + 0.008 * layer
        self.root = f"/filters/{kind}"
        self.cloud: viser.BatchedMeshHandle | None = None
        self.cloud_size = -1
        self.alpha = np.ones(0, dtype=np.float32)  # the drawn particles' opacities
        self.path = scene.add_line_segments(
            f"{self.root}/path",
            polyline_segments(np.zeros((1, 2)), self.z),
            color,
            thickness=style.line,
        )
        # The marker sits under its own cloud: a tight cloud stays visible on top of it.
        self.marker = _Marker(scene, f"{self.root}/estimate", color, style.marker, self.z - 0.01)

    def draw(self, f: FilterFrame, layers: Layers | None = None) -> None:
        layers = layers or Layers()
        self.path.visible = layers.paths
        if layers.paths:
            self.path.points = polyline_segments(layers.trail_of(f.path), self.z)
        self.marker.frame.visible = layers.estimates
        self.marker.move(f.estimate)
        if f.particles is None or f.weights is None or not layers.clouds:
            if self.cloud is not None:
                self.cloud.remove()
                self.cloud, self.cloud_size = None, -1
            return
        stride = drawn_stride(len(f.particles))
        p, w = f.particles[::stride], f.weights[::stride]
        scale, self.alpha = weight_glyphs(w)
        colors = shaded(self.color, self.alpha)
        positions = np.concatenate([p[:, :2], np.full((len(p), 1), self.z)], axis=1)
        wxyzs = yaw_wxyz(p[:, 2])
        if self.cloud is None:
            self.cloud = add_arrows(
                self.scene,
                f"{self.root}/cloud",
                self.style.particle,
                wxyzs,
                positions,
                colors,
                scales=scale,
            )
            self.cloud_size = len(p)
            return
        # A new particle count resizes the node in place (same mesh, same material).
        self.cloud.batched_positions = positions
        self.cloud.batched_wxyzs = wxyzs
        self.cloud.batched_scales = scale
        self.cloud.batched_colors = colors
        self.cloud_size = len(p)

    def remove(self) -> None:
        self.scene.remove_by_name(self.root)


def add_floor(scene: viser.SceneApi, prefix: str, width: int, height: int) -> None:
    """The floor of a ``width`` x ``height`` world and its unit grid, as ``prefix/floor`` and
    ``prefix/grid`` (the Lab's world and the editor's draft look the same)."""
    vertices, faces = floor_mesh(width, height)
    scene.add_mesh_simple(
        f"{prefix}/floor",
        vertices,
        faces,
        color=FLOOR_COLOR,
        cast_shadow=False,
        receive_shadow=False,
        flat_shading=True,
    )
    scene.add_line_segments(
        f"{prefix}/grid",
        grid_lines(width, height, z=0.003),
        GRID_COLOR,
        thickness=1.0,
        thickness_units="screen",
    )


def add_walls(scene: viser.SceneApi, name: str, blocked: np.ndarray, height: float) -> bool:
    """The blocked cells as blocks ``height`` tall, one mesh ``name``; False (nothing drawn)
    when no cell is blocked."""
    vertices, faces = block_mesh(blocked, height)
    if not len(faces):
        return False
    scene.add_mesh_simple(
        name,
        vertices,
        faces,
        color=WALL_COLOR,
        flat_shading=True,
        side="double",
        cast_shadow=False,
        receive_shadow=False,
    )
    return True


def add_border(
    scene: viser.SceneApi, prefix: str, width: int, height: int, z: float, thickness: float
) -> None:
    """The outline of a ``width`` x ``height`` world at height ``z``, as ``prefix/border``."""
    scene.add_line_segments(
        f"{prefix}/border",
        rectangle_outline(width, height, z),
        BORDER_COLOR,
        thickness=thickness,
    )


def add_arrows(
    scene: viser.SceneApi,
    name: str,
    size: float,
    wxyzs: np.ndarray,
    positions: np.ndarray,
    colors: np.ndarray | tuple[int, int, int],
    *,
    scales: np.ndarray | None = None,
    opacities: np.ndarray | None = None,
) -> viser.BatchedMeshHandle:
    """Flat arrowheads of length ``size``, one batch ``name`` (particle clouds, twin ghosts):
    two-sided, flat-shaded and out of the shadow pass, so they read the same from any camera."""
    return scene.add_batched_meshes_simple(
        name,
        ARROW_VERTICES * size,
        ARROW_FACES,
        batched_wxyzs=wxyzs,
        batched_positions=positions,
        batched_scales=scales,
        batched_colors=colors,
        batched_opacities=opacities,
        lod="off",
        side="double",
        flat_shading=True,
        cast_shadow=False,
        receive_shadow=False,
    )


def add_beacons(
    scene: viser.SceneApi, prefix: str, beacons: np.ndarray, style: Style, z: float
) -> viser.BatchedMeshHandle:
    """Beacons (n, 2) as diamonds at height ``z``, one batch ``prefix/beacons`` (the Lab's world
    and the editor's draft look the same)."""
    positions = np.concatenate([beacons, np.full((len(beacons), 1), z)], axis=1)
    return scene.add_batched_meshes_simple(
        f"{prefix}/beacons",
        DIAMOND_VERTICES * style.beacon,
        DIAMOND_FACES,
        batched_wxyzs=np.tile([1.0, 0.0, 0.0, 0.0], (len(beacons), 1)),
        batched_positions=positions,
        batched_colors=BEACON_COLOR,
        lod="off",
        flat_shading=True,
        cast_shadow=False,
        receive_shadow=False,
    )


class SceneView:
    """One tab's scene: :meth:`show_world` once per world, :meth:`draw` once per frame."""

    def __init__(self, scene: viser.SceneApi) -> None:
        self.scene = scene
        self.show_measurement = True  # draw the lines to the measured beacons
        self.layers = Layers()
        self.show_heatmap = False  # the likelihood of the current measurement on the floor
        self._heat: viser.ImageHandle | None = None
        self.measurement_shown = False  # they are drawn now (for the legend)
        self._range_labels: list[viser.LabelHandle] = []
        self.world: World | None = None
        self.style = Style()
        self._filters: dict[str, _FilterNodes] = {}
        self._truth_path: viser.LineSegmentsHandle | None = None
        self._truth_marker: _Marker | None = None

    def show_world(self, world: World) -> None:
        """Clear everything and draw a world's static parts."""
        self.clear()
        self.world, self.style = world, Style.for_world(world)
        w, h = world.width, world.height
        s = self.scene
        add_floor(s, "/world", w, h)
        add_walls(s, "/world/obstacles", world.blocked, WALL_HEIGHT)
        add_beacons(s, "/world", world.beacon_array, self.style, WALL_HEIGHT + 0.12)
        add_border(s, "/world", w, h, WALL_HEIGHT + 0.01, self.style.line * 1.5)
        z = WALL_HEIGHT + 0.1
        self._truth_path = s.add_line_segments(
            "/truth/path",
            polyline_segments(np.zeros((1, 2)), z),
            TRUTH_COLOR,
            thickness=self.style.line * 1.3,
        )
        self._truth_marker = _Marker(
            s, "/truth/pose", TRUTH_COLOR, self.style.marker * 1.15, z + 0.05
        )

    def draw(self, frame: Frame) -> None:
        """Show one frame: truth so far, and per enabled filter its cloud, marker and path."""
        if self.world is not frame.world or self._truth_path is None:
            self.show_world(frame.world)
        assert self._truth_path is not None and self._truth_marker is not None
        z = WALL_HEIGHT + 0.1
        self._truth_path.points = polyline_segments(self.layers.trail_of(frame.true_path), z)
        self._truth_marker.move(frame.true_pose)
        shown = {f.slot for f in frame.filters}
        for kind in [k for k in self._filters if k not in shown]:
            self._filters.pop(kind).remove()
        self._draw_measurement(frame)
        self._draw_heatmap(frame)
        for layer, f in enumerate(frame.filters):
            nodes = self._filters.get(f.slot)
            if nodes is None or nodes.color != tuple(f.color):
                if nodes is not None:
                    nodes.remove()
                nodes = _FilterNodes(self.scene, f.slot, tuple(f.color), self.style, layer)
                self._filters[f.slot] = nodes
            nodes.draw(f, self.layers)

    def _draw_measurement(self, frame: Frame) -> None:
        """Lines from the true pose to the beacons measured at this step, each labelled with
        its noisy range (what the filters were given), or nothing when switched off."""
        if not self.show_measurement or frame.measured is None or frame.measurement is None:
            if self.measurement_shown:
                self.scene.remove_by_name("/measurement")
                self._range_labels = []
                self.measurement_shown = False
            return
        z = WALL_HEIGHT + 0.09
        beacons = frame.world.beacon_array[frame.measured]
        start = np.broadcast_to(frame.true_pose[:2], beacons.shape)
        segments = np.stack([start, beacons], axis=1)  # (k, 2, 2)
        points = np.concatenate([segments, np.full((*segments.shape[:2], 1), z)], axis=-1)
        self.scene.add_line_segments(
            "/measurement/lines", points, MEASURE_COLOR, thickness=self.style.line * 0.8
        )
        if len(self._range_labels) != len(beacons):
            self.scene.remove_by_name("/measurement/ranges")
            self._range_labels = [
                self.scene.add_label(
                    f"/measurement/ranges/{i}", "", font_screen_scale=0.8, anchor="center-center"
                )
                for i in range(len(beacons))
            ]
        for label, a, b, r in zip(
            self._range_labels, start, beacons, frame.measurement, strict=True
        ):
            where = a + 0.62 * (b - a)  # nearer the beacon: the labels do not pile up
            label.position = (float(where[0]), float(where[1]), z + 0.02)
            label.text = f"{r:.2f}"
        self.measurement_shown = True

    def _draw_heatmap(self, frame: Frame) -> None:
        """The likelihood of this step's measurement over the map (the PF's Gaussian range
        likelihood, sigma 0.3), as a red overlay on the floor: bright where a particle would
        get a large weight from this measurement alone."""
        if not self.show_heatmap or frame.measurement is None:
            if self._heat is not None:
                self._heat.remove()
                self._heat = None
            return
        values = likelihood_map(frame.world, frame.measurement, HEAT_LIKELIHOOD, HEAT_PER_CELL)
        rgba = np.zeros((*values.shape, 4), dtype=np.uint8)
        rgba[..., :3] = MEASURE_COLOR
        rgba[..., 3] = (200 * np.sqrt(values)).astype(np.uint8)
        image = rgba[::-1]  # image rows run top-down, the map's rows bottom-up
        w, h = frame.world.width, frame.world.height
        if self._heat is not None:
            self._heat.image = image
            return
        self._heat = self.scene.add_image(
            "/heat",
            image,
            render_width=float(w),
            render_height=float(h),
            format="png",
            cast_shadow=False,
            receive_shadow=False,
            position=(w / 2, h / 2, 0.006),
        )

    def recolor_cloud(self, kind: str, colors: np.ndarray | None) -> bool:
        """Colour a filter's drawn cloud per particle, ``colors`` (K, 3) RGB 0-255, or back
        to the filter's own colour with None (for extension panels, e.g. mode colouring),
        shaded by weight as always. The colours last until the next frame is drawn (a panel
        recolours after each draw). False when the filter has no drawn cloud of K particles
        (drawn thinned: :func:`drawn_stride`)."""
        nodes = self._filters.get(kind)
        if nodes is None or nodes.cloud is None:
            return False
        if colors is None:
            nodes.cloud.batched_colors = shaded(nodes.color, nodes.alpha)
            return True
        colors = np.asarray(colors)
        colors = colors[:: drawn_stride(len(colors))]  # the particles the cloud draws
        if colors.shape != (nodes.cloud_size, 3):
            return False
        nodes.cloud.batched_colors = shaded(colors, nodes.alpha)
        return True

    def clear(self) -> None:
        """Remove everything this view drew."""
        for name in ("/ext", "/filters", "/truth", "/world", "/measurement", "/heat"):
            self.scene.remove_by_name(name)
        self._range_labels = []
        self.measurement_shown = False
        self._heat = None
        self._filters.clear()
        self._truth_path = None
        self._truth_marker = None
        self.world = None


def configure_lighting(scene: viser.SceneApi) -> None:
    """Flat, true-to-colour lighting for a map: no environment reflections, a strong ambient
    light and a soft light from above-left so wall sides read as 3D when orbiting."""
    scene.configure_environment_map(None)
    scene.configure_default_lights(enabled=False, cast_shadow=False)
    scene.add_light_ambient("/lights/ambient", intensity=2.0)
    scene.add_light_directional(
        "/lights/sun", intensity=1.0, wxyz=(0.92, 0.28, -0.28, 0.0), position=(0.0, 0.0, 10.0)
    )


@dataclass(frozen=True)
class CameraFraming:
    """Where :func:`frame_camera` put a client's camera, and for which canvas shape."""

    aspect: float
    position: np.ndarray
    look_at: np.ndarray

    def untouched(self, camera: viser.CameraHandle) -> bool:
        """True while the user has not moved the camera away from this framing."""
        tolerance = 0.02 * float(np.linalg.norm(self.position - self.look_at))
        return bool(
            np.allclose(camera.position, self.position, atol=tolerance)
            and np.allclose(camera.look_at, self.look_at, atol=tolerance)
        )


def top_down_pose(
    world: World, fov: float, aspect: float, margin: float = 1.08
) -> tuple[np.ndarray, np.ndarray]:
    """Camera position and look-at point that show the whole world from straight above."""
    half_h = world.height / 2 * margin
    half_w = world.width / 2 * margin
    tan = math.tan(fov / 2)
    distance = max(half_h / tan, half_w / (tan * aspect)) + WALL_HEIGHT
    cx, cy = world.width / 2, world.height / 2
    # A hair of tilt towards -y fixes the orbit's azimuth so +y is up on screen.
    position = np.array([cx, cy - distance * 1e-3, distance])
    return position, np.array([cx, cy, 0.0])


def frame_camera(client: viser.ClientHandle, world: World) -> CameraFraming:
    """Look straight down on the whole world (screen-up = +y), whatever the canvas's shape."""
    fov = client.camera.fov if client.camera.fov > 0 else math.radians(75.0)
    try:
        aspect = client.camera.aspect
    except ZeroDivisionError:
        aspect = 16 / 9
    aspect = aspect if aspect > 0 else 16 / 9
    position, look_at = top_down_pose(world, fov, aspect)
    distance = float(position[2])
    client.camera.position = position
    client.camera.look_at = look_at
    client.camera.far = max(1000.0, distance * 4)
    return CameraFraming(aspect, position, look_at)


def follow_camera(client: viser.ClientHandle, pose: np.ndarray) -> None:
    """Centre the camera on ``pose`` (x, y) from straight above, keeping its distance (the
    user's zoom) and the screen-up = +y orientation."""
    camera = client.camera
    position = np.asarray(camera.position, dtype=np.float64)
    look_at = np.asarray(camera.look_at, dtype=np.float64)
    distance = max(float(np.linalg.norm(position - look_at)), 1.0)
    target = np.array([float(pose[0]), float(pose[1]), 0.0])
    camera.position = target + np.array([0.0, -distance * 1e-3, distance])
    camera.look_at = target  # after the position, as frame_camera does
