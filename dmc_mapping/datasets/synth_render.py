"""The camera images of ``dmc-mapping synth``: a small painter's-algorithm projector of the world.

The route is "unrolled" into a straight road (x right, y up, z forward, metres) and a place's
objects are drawn only until the camera reaches it, so after a junction the road simply continues
(the odometry of :mod:`dmc_mapping.datasets.synth_world` turns there). Frames are drawn at
``SUPERSAMPLE`` times the size with cv2 and reduced, then the traversal's appearance is applied.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from dmc_mapping.datasets.synth_world import FAR_M, LANE_HALF, ROAD_HALF, WALK, Appearance, Colour, Place, World

NEAR_M = 0.3                               # near clip plane of the camera (m)
SUPERSAMPLE = 2                            # drawn at this multiple of the size and reduced: smooth edges


@dataclass
class _Camera:
    x: float
    y: float
    z: float
    yaw: float
    pitch: float
    f: float
    cx: float
    cy: float

    def to_camera(self, pts: np.ndarray) -> np.ndarray:
        d = pts - np.array([self.x, self.y, self.z])
        cy_, sy_ = math.cos(self.yaw), math.sin(self.yaw)
        x1 = d[:, 0] * cy_ - d[:, 2] * sy_
        z1 = d[:, 0] * sy_ + d[:, 2] * cy_
        cp, sp = math.cos(self.pitch), math.sin(self.pitch)
        y2 = d[:, 1] * cp - z1 * sp
        z2 = d[:, 1] * sp + z1 * cp
        return np.stack([x1, y2, z2], axis=1)

    def project(self, cam: np.ndarray) -> np.ndarray:
        return np.stack([self.cx + self.f * cam[:, 0] / cam[:, 2], self.cy - self.f * cam[:, 1] / cam[:, 2]], axis=1)


def _clip_near(cam: np.ndarray) -> np.ndarray:
    """Sutherland-Hodgman against the plane z = NEAR_M (camera coordinates)."""
    if (cam[:, 2] >= NEAR_M).all():
        return cam
    out = []
    n = len(cam)
    for i in range(n):
        a, b = cam[i], cam[(i + 1) % n]
        a_in, b_in = a[2] >= NEAR_M, b[2] >= NEAR_M
        if a_in:
            out.append(a)
        if a_in != b_in:
            t = (NEAR_M - a[2]) / (b[2] - a[2])
            out.append(a + t * (b - a))
    return np.array(out) if out else np.empty((0, 3))


@dataclass
class _Canvas:
    camera: _Camera
    appearance: Appearance
    ground: list[tuple[np.ndarray, Colour]] = field(default_factory=list)
    polys: list[tuple[float, np.ndarray, Colour]] = field(default_factory=list)      # depth, camera points
    discs: list[tuple[float, np.ndarray, float, Colour]] = field(default_factory=list)  # depth, centre, radius
    order: list[tuple[float, int, int]] = field(default_factory=list)   # (depth, 0 poly | 1 disc, index), drawing order

    def _haze(self, colour: Colour, depth: float) -> Colour:
        a = self.appearance.haze * (1.0 - math.exp(-max(depth, 0.0) / 55.0))
        h = self.appearance.sky_horizon
        return (colour[0] * (1 - a) + h[0] * a, colour[1] * (1 - a) + h[1] * a, colour[2] * (1 - a) + h[2] * a)

    def ground_quad(self, x0: float, x1: float, z0: float, z1: float, colour: Colour, y: float = 0.0) -> None:
        z0, z1 = max(z0, self.camera.z - 5.0), min(z1, self.camera.z + FAR_M)
        if z1 > z0:
            self.ground.append((np.array([[x0, y, z0], [x1, y, z0], [x1, y, z1], [x0, y, z1]]), colour))

    def ground_poly(self, pts: np.ndarray, colour: Colour) -> None:
        self.ground.append((pts, colour))

    def wall(self, pts: np.ndarray, colour: Colour) -> None:
        """A vertical polygon (3D vertices); drawn far to near with the other solids."""
        cam = self.camera.to_camera(pts)
        depth = float(cam[:, 2].mean())
        if depth > FAR_M or (cam[:, 2] < NEAR_M).all():
            return
        self.order.append((depth, 0, len(self.polys)))
        self.polys.append((depth, cam, colour))

    def disc(self, centre: tuple[float, float, float], radius: float, colour: Colour) -> None:
        cam = self.camera.to_camera(np.array([centre], dtype=float))
        if NEAR_M * 4 < cam[0, 2] < FAR_M:
            depth = float(cam[0, 2]) - 0.01
            self.order.append((depth, 1, len(self.discs)))
            self.discs.append((depth, cam, radius, colour))

    def _fill(self, img: np.ndarray, cam: np.ndarray, colour: Colour, depth: float) -> None:
        import cv2

        cam = _clip_near(cam)
        if len(cam) < 3:
            return
        pts = self.camera.project(cam)
        pts = np.clip(pts, -1e5, 1e5)
        cv2.fillPoly(img, [np.round(pts * 16).astype(np.int32)], self._haze(colour, depth), cv2.LINE_AA, 4)

    def render(self, img: np.ndarray) -> None:
        import cv2

        for pts, colour in self.ground:
            cam = self.camera.to_camera(pts)
            self._fill(img, cam, colour, float(np.clip(cam[:, 2], 0, None).mean()))
        # far to near; equal depths keep drawing order, so a sign drawn after its board stays on top
        for depth, kind, index in sorted(self.order, key=lambda item: -item[0]):
            if kind == 0:
                _, cam, colour = self.polys[index]
                self._fill(img, cam, colour, depth)
                continue
            _, cam, radius, colour = self.discs[index]
            centre = self.camera.project(cam)[0]
            r = self.camera.f * radius / cam[0, 2]
            if r >= 0.5:
                cv2.circle(img, (round(centre[0] * 16), round(centre[1] * 16)), round(r * 16),
                           self._haze(colour, depth), -1, cv2.LINE_AA, 4)


def _box(canvas: _Canvas, x0: float, x1: float, z0: float, z1: float, y0: float, y1: float, colour: Colour) -> None:
    """An axis-aligned box: the faces a forward camera can see (front, sides, top when low)."""
    shade = (colour[0] * 0.75, colour[1] * 0.75, colour[2] * 0.75)
    canvas.wall(np.array([[x0, y0, z0], [x1, y0, z0], [x1, y1, z0], [x0, y1, z0]]), colour)
    cx = canvas.camera.x
    side_x = x1 if cx > x1 else x0 if cx < x0 else None
    if side_x is not None and z1 > z0:
        canvas.wall(np.array([[side_x, y0, z0], [side_x, y0, z1], [side_x, y1, z1], [side_x, y1, z0]]), shade)


def _facade_windows(canvas: _Canvas, x: float, z0: float, z1: float, height: float, colour: Colour) -> None:
    """Windows on a wall parallel to the road at lateral ``x``."""
    rows = max(1, int((height - 1.5) // 3.0))
    cols = max(1, int((z1 - z0 - 1.0) // 2.6))
    for r in range(rows):
        y = 1.6 + 3.0 * r
        for c in range(cols):
            z = z0 + 1.0 + 2.6 * c
            canvas.wall(np.array([[x, y, z], [x, y, z + 1.3], [x, y + 1.5, z + 1.3], [x, y + 1.5, z]]), colour)


def _front_windows(canvas: _Canvas, z: float, x0: float, x1: float, height: float, colour: Colour) -> None:
    """Windows on a wall facing the camera at distance ``z``."""
    rows = max(1, int((height - 1.5) // 3.0))
    cols = max(1, int((x1 - x0 - 1.0) // 2.8))
    for r in range(rows):
        y = 1.6 + 3.0 * r
        for c in range(cols):
            x = x0 + 1.0 + 2.8 * c
            canvas.wall(np.array([[x, y, z], [x + 1.4, y, z], [x + 1.4, y + 1.6, z], [x, y + 1.6, z]]), colour)


def _pole(canvas: _Canvas, x: float, z: float, height: float, colour: Colour, width: float = 0.12) -> None:
    canvas.wall(np.array([[x - width, 0, z], [x + width, 0, z], [x + width, height, z], [x - width, height, z]]), colour)


def _draw_roadside(canvas: _Canvas, world: World, s: float) -> None:
    for block in world.blocks:
        if block.z1 < s - 2 or block.z0 > s + FAR_M:
            continue
        edge = block.side * (ROAD_HALF + WALK + block.setback)
        if block.tree:
            x = block.side * (ROAD_HALF + WALK - 0.8 + block.setback * 0.3)
            _pole(canvas, x, block.z0, block.height * 0.55, (80, 60, 40), 0.18)
            canvas.disc((x, block.height * 0.7, block.z0 + 0.01), block.height * 0.32, block.colour)
            continue
        depth = 12.0
        x0, x1 = (edge - depth, edge) if block.side < 0 else (edge, edge + depth)
        _box(canvas, x0, x1, block.z0, block.z1, 0.0, block.height, block.colour)
        dark = (block.colour[0] * 0.35, block.colour[1] * 0.4, block.colour[2] * 0.5)
        _facade_windows(canvas, edge, block.z0, block.z1, block.height, dark)
    for car in world.cars:
        if car.z < s - 2 or car.z > s + FAR_M:
            continue
        x = car.side * (ROAD_HALF - 0.95)
        x0, x1 = x - 0.9, x + 0.9
        _box(canvas, x0, x1, car.z, car.z + 4.2, 0.25, 1.0, car.colour)
        _box(canvas, x0 + 0.15, x1 - 0.15, car.z + 1.1, car.z + 3.2, 1.0, 1.45, (40, 45, 55))
        canvas.disc((x0, 0.3, car.z + 0.8), 0.3, (20, 20, 20))


def _draw_crossing(canvas: _Canvas, place: Place) -> None:
    p = place.position
    stripe, gap = (0.5, 0.5) if place.variant % 2 == 0 else (0.6, 0.6)
    x = -ROAD_HALF + 0.3
    while x + stripe <= ROAD_HALF - 0.2:
        canvas.ground_quad(x, x + stripe, p, p + place.size, (235, 235, 230), 0.003)
        x += stripe + gap
    for side in (-1, 1):
        xs = side * (ROAD_HALF + 0.5)
        for z in (p - 0.6, p + place.size + 0.6):
            _pole(canvas, xs, z, 2.6, (30, 30, 30), 0.06)
            canvas.disc((xs, 2.85, z), 0.25, (250, 170, 30))
        # the blue "pedestrian crossing" sign on the near pole
        z = p - 0.6
        canvas.wall(np.array([[xs - 0.35, 1.8, z - 0.01], [xs + 0.35, 1.8, z - 0.01], [xs + 0.35, 2.5, z - 0.01],
                              [xs - 0.35, 2.5, z - 0.01]]), (30, 70, 170))
        canvas.wall(np.array([[xs - 0.15, 1.9, z - 0.02], [xs + 0.15, 1.9, z - 0.02], [xs, 2.4, z - 0.02]]), (240, 240, 240))


def _draw_side_roads(canvas: _Canvas, world: World, z0: float, z1: float, sides: Sequence[int]) -> None:
    for side in sides:
        x0, x1 = (-80.0, -ROAD_HALF) if side < 0 else (ROAD_HALF, 80.0)
        canvas.ground_quad(x0, x1, z0, z1, world.asphalt, 0.002)
        # centre line of the side road, and the corner kerbs beyond it
        canvas.ground_quad(x0, x1, (z0 + z1) / 2 - 0.06, (z0 + z1) / 2 + 0.06, (225, 225, 215), 0.004)


def _draw_four_way(canvas: _Canvas, world: World, place: Place) -> None:
    p, w = place.position, place.size
    _draw_side_roads(canvas, world, p, p + w, (-1, 1))
    canvas.ground_quad(-ROAD_HALF, 0.0, p - 0.5, p - 0.1, (235, 235, 230), 0.004)    # stop line
    height = 3.0 + 2.0 * (place.variant % 3)
    for side in (-1, 1):   # corner buildings, set back behind the footpaths of both roads
        inner = side * (ROAD_HALF + WALK + 2.0)
        x0, x1 = sorted((inner, inner + side * 12.0))
        _box(canvas, x0, x1, p - 14.0, p - 2.5, 0.0, height, place.colour)
        _box(canvas, x0, x1, p + w + 2.5, p + w + 14.0, 0.0, height, place.colour)
    if place.variant != 3:
        for side in (-1, 1):
            xs = side * (ROAD_HALF + 0.6)
            _pole(canvas, xs, p - 0.8, 3.2, (40, 40, 40), 0.08)
            canvas.wall(np.array([[xs - 0.2, 2.3, p - 0.85], [xs + 0.2, 2.3, p - 0.85], [xs + 0.2, 3.3, p - 0.85],
                                  [xs - 0.2, 3.3, p - 0.85]]), (25, 25, 25))
            lit = (230, 40, 30) if place.variant % 2 == 0 else (40, 220, 90)
            canvas.disc((xs, 3.05 if place.variant % 2 == 0 else 2.5, p - 0.9), 0.12, lit)


def _draw_t_junction(canvas: _Canvas, world: World, place: Place) -> None:
    p, w = place.position, place.size
    _draw_side_roads(canvas, world, p, p + w, (-1, 1))
    canvas.ground_quad(-ROAD_HALF, ROAD_HALF, p, p + w, world.asphalt, 0.002)
    for k in range(8):   # give-way dashes
        x = -ROAD_HALF + 0.2 + 0.6 * k
        canvas.ground_quad(x, x + 0.35, p - 0.5, p - 0.2, (235, 235, 230), 0.004)
    far = p + w
    canvas.ground_quad(-80.0, 80.0, far, far + WALK, world.walk, 0.003)
    height = 7.0 + 2.0 * place.variant
    canvas.wall(np.array([[-60, 0, far + WALK + 1], [60, 0, far + WALK + 1], [60, height, far + WALK + 1],
                          [-60, height, far + WALK + 1]]), place.colour)
    dark = (place.colour[0] * 0.35, place.colour[1] * 0.4, place.colour[2] * 0.5)
    _front_windows(canvas, far + WALK + 0.99, -30.0, 30.0, height, dark)
    # the no-through-road sign ahead: a black and yellow chevron board across the junction
    z = far + 0.4
    canvas.wall(np.array([[-1.6, 0.9, z], [1.6, 0.9, z], [1.6, 1.6, z], [-1.6, 1.6, z]]), (240, 200, 30))
    for k in range(4):
        x = -1.4 + 0.8 * k
        zc = z - 0.01
        canvas.wall(np.array([[x, 0.95, zc], [x + 0.3, 1.25, zc], [x, 1.55, zc], [x - 0.15, 1.55, zc],
                              [x + 0.15, 1.25, zc], [x - 0.15, 0.95, zc]]), (20, 20, 20))


def _circle(cx: float, cz: float, radius: float, y: float, n: int = 48) -> np.ndarray:
    a = np.linspace(0, 2 * math.pi, n, endpoint=False)
    return np.stack([cx + radius * np.cos(a), np.full(n, y), cz + radius * np.sin(a)], axis=1)


def _draw_roundabout(canvas: _Canvas, world: World, place: Place) -> None:
    r = place.size
    cz = place.position + 6.0 + r
    canvas.ground_poly(_circle(0.0, cz, r + 7.5, 0.002), world.asphalt)
    for k in range(8):   # give-way dashes at the entry
        x = -ROAD_HALF + 0.2 + 0.6 * k
        canvas.ground_quad(x, x + 0.35, place.position - 0.5, place.position - 0.2, (235, 235, 230), 0.004)
    canvas.ground_poly(_circle(0.0, cz, r + 0.35, 0.004), (225, 225, 220))                    # mountable kerb
    # the raised island: a kerb ring seen from the side, then grass on top
    arc = np.linspace(math.pi, 2 * math.pi, 17)   # the half of the kerb facing the camera
    near = np.stack([r * np.cos(arc), np.zeros_like(arc), cz + r * np.sin(arc)], axis=1)
    kerb = (200, 195, 60) if place.variant % 2 else (230, 230, 230)
    lift = np.array([0.0, 0.45, 0.0])
    for a, b in itertools.pairwise(near):
        canvas.wall(np.array([a, b, b + lift, a + lift]), kerb)
    canvas.ground_poly(_circle(0.0, cz, r, 0.45), (70, 130, 55))
    # the "roundabout ahead" warning sign on the left verge, well before the entry
    zs, xs = place.position - 12.0, -(ROAD_HALF + 0.8)
    _pole(canvas, xs, zs, 2.0, (120, 120, 120), 0.05)
    canvas.wall(np.array([[xs - 0.5, 1.9, zs - 0.01], [xs + 0.5, 1.9, zs - 0.01], [xs, 2.75, zs - 0.01]]), (210, 30, 30))
    canvas.wall(np.array([[xs - 0.33, 2.0, zs - 0.02], [xs + 0.33, 2.0, zs - 0.02], [xs, 2.56, zs - 0.02]]), (245, 245, 245))
    canvas.disc((xs, 2.2, zs - 0.03), 0.12, (20, 20, 20))
    # chevron board facing the approach, and a tree or a monument in the middle
    z = cz - r + 0.3
    canvas.wall(np.array([[-1.5, 0.5, z], [1.5, 0.5, z], [1.5, 1.3, z], [-1.5, 1.3, z]]), (20, 20, 20))
    for k in range(4):
        x = -1.2 + 0.75 * k
        canvas.wall(np.array([[x, 0.55, z - 0.01], [x + 0.3, 0.9, z - 0.01], [x, 1.25, z - 0.01], [x - 0.18, 1.25, z - 0.01],
                              [x + 0.12, 0.9, z - 0.01], [x - 0.18, 0.55, z - 0.01]]), (245, 245, 245))
    if place.variant < 2:
        _pole(canvas, 0.0, cz, 3.0, (80, 60, 40), 0.25)
        canvas.disc((0.0, 4.2, cz), 2.8, (50, 105, 45))
    else:
        _box(canvas, -0.8, 0.8, cz - 0.8, cz + 0.8, 0.3, 2.6, place.colour)
    # exits: side roads leaving the circle
    _draw_side_roads(canvas, world, cz - 3.5, cz + 3.5, (-1, 1))


def render_frame(
    world: World, appearance: Appearance, s: float, size: tuple[int, int], rng: np.random.Generator
) -> np.ndarray:
    """One RGB frame of the camera at route position ``s`` (metres)."""
    import cv2

    width, height = size
    w2, h2 = width * SUPERSAMPLE, height * SUPERSAMPLE
    jitter = rng.normal(0.0, 0.15, 2)   # vehicle pitch/yaw vibration, degrees
    camera = _Camera(x=-LANE_HALF / 2 + appearance.lateral, y=appearance.height, z=s,
                     yaw=math.radians(appearance.yaw_deg + jitter[0]), pitch=math.radians(appearance.pitch_deg + jitter[1]),
                     f=0.8 * w2, cx=w2 / 2, cy=h2 / 2)
    img = np.empty((h2, w2, 3), dtype=np.uint8)
    t = np.linspace(0.0, 1.0, h2)[:, None]
    top, hor = np.array(appearance.sky_top), np.array(appearance.sky_horizon)
    img[:] = np.clip(top * (1 - t) + hor * t, 0, 255).astype(np.uint8)[:, None, :]
    canvas = _Canvas(camera, appearance)
    canvas.ground_quad(-400, 400, s - 5, s + FAR_M * 4, world.verge)
    canvas.ground_quad(-ROAD_HALF - WALK, ROAD_HALF + WALK, s - 5, s + FAR_M, world.walk, 0.001)
    canvas.ground_quad(-ROAD_HALF, ROAD_HALF, s - 5, s + FAR_M, world.asphalt, 0.0015)
    for side in (-1, 1):   # edge lines
        x = side * LANE_HALF
        canvas.ground_quad(x - 0.06, x + 0.06, s - 5, s + FAR_M, (220, 220, 210), 0.002)
    dash0 = math.floor((s - 5) / 9.0) * 9.0
    for z in np.arange(dash0, s + FAR_M, 9.0):   # centre dashes, fixed to the world so they move past
        canvas.ground_quad(-0.07, 0.07, float(z), float(z) + 3.0, (230, 230, 220), 0.002)
    for place in world.places:
        if not (place.position - s >= -0.5 and place.position - s < FAR_M):
            continue
        if place.scene_class == "pedestrian_crossing":
            _draw_crossing(canvas, place)
        elif place.scene_class == "roundabout":
            _draw_roundabout(canvas, world, place)
        elif place.scene_class == "four_way_junction":
            _draw_four_way(canvas, world, place)
        else:
            _draw_t_junction(canvas, world, place)
    _draw_roadside(canvas, world, s)
    canvas.render(img)
    img = cv2.resize(img, (width, height), interpolation=cv2.INTER_AREA)
    if appearance.blur > 0.3:
        img = cv2.GaussianBlur(img, (0, 0), appearance.blur)
    out = (img.astype(np.float32) / 255.0) ** appearance.gamma
    out = out * appearance.gain * np.array(appearance.balance, dtype=np.float32)
    out = out * 255.0 + rng.normal(0.0, appearance.noise, out.shape).astype(np.float32)
    return np.clip(np.round(out), 0, 255).astype(np.uint8)
