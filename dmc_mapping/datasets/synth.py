"""``dmc-mapping synth``: synthetic traversals of one route with known scene classes.

A forward camera drives a road that passes the St. Lucia scene classes (pedestrian crossing,
roundabout, four-way junction, T-junction) with plain road (``undefined``) between them. Each
traversal renders the same world under its own lighting, colour balance, haze, sensor noise and a
small viewpoint shift, so a map built from one traversal can be localised against another with
ground truth known exactly. Everything derives from the seed through fixed-order numpy generators
and fixed stamps: the same arguments give bit-identical bags.

The renderer is a small painter's-algorithm projector: the route is "unrolled" into a straight
road (x right, y up, z forward, metres) and a place's objects are drawn only until the camera
reaches it, so after a junction the road simply continues. The odometry, however, turns at
junctions and roundabouts, as a vehicle's would.
"""

from __future__ import annotations

import argparse
import itertools
import math
import shutil
import sys
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from dmc_mapping.core.geodesy import headings_from_track, yaw_to_quaternion

SCENE_CLASSES = ("pedestrian_crossing", "roundabout", "four_way_junction", "t_junction")
UNDEFINED = "undefined"
ALL_CLASSES = (*SCENE_CLASSES, UNDEFINED)

EPOCH_NS = 1_700_000_000 * 1_000_000_000   # fixed start stamp: bags never depend on the wall clock
TRAVERSAL_SPACING_NS = 86_400 * 1_000_000_000  # traversals are "recorded" a day apart
FRAME_PERIOD_NS = 100_000_000              # 10 Hz camera
STEP_M = 1.5                               # metres per frame (15 m/s)
LABEL_NEAR_M = 0.0                         # a frame shows place P as its class while 0 <= P - s <= LABEL_FAR_M
LABEL_FAR_M = 22.0
ROAD_HALF = 5.0                            # kerb to centre line: a 3.5 m lane and a parking strip
LANE_HALF = 3.5
WALK = 2.5                                 # footpath width
FAR_M = 160.0
NEAR_M = 0.3
SUPERSAMPLE = 2

Colour = tuple[float, float, float]


# ----------------------------------------------------------------------------------------- world
@dataclass(frozen=True)
class Place:
    position: float          # route metres of the place's near edge (stop line, stripes)
    scene_class: str
    turn_deg: float          # heading change of the odometry after the place
    size: float              # side-road width / roundabout radius / stripe-block depth
    colour: Colour           # facade (T), island (roundabout), sign colour variations
    variant: int             # small structural variations (lights present, stripe count...)

    @property
    def extent(self) -> float:
        """Route metres the place occupies beyond its near edge."""
        if self.scene_class == "roundabout":
            return 2 * self.size + 12.0
        return self.size


@dataclass(frozen=True)
class Block:
    """A building along one side of the road (or a tree when ``tree``)."""

    side: int                # -1 left, +1 right
    z0: float
    z1: float
    setback: float
    height: float
    colour: Colour
    tree: bool = False


@dataclass(frozen=True)
class ParkedCar:
    side: int
    z: float
    colour: Colour


@dataclass
class World:
    places: list[Place]
    blocks: list[Block]
    cars: list[ParkedCar]
    length: float
    asphalt: Colour
    verge: Colour
    walk: Colour

    def label_at(self, s: float) -> str:
        for place in self.places:
            if LABEL_NEAR_M <= place.position - s <= LABEL_FAR_M:
                return place.scene_class
        return UNDEFINED

    def blocked(self, z0: float, z1: float) -> bool:
        """True when a roadside object would stand in a place's side road or roundabout."""
        for p in self.places:
            lo, hi = p.position - 4.0, p.position + p.extent + 4.0
            if p.scene_class == "roundabout":
                lo -= 4.0
            if p.scene_class != "pedestrian_crossing" and z1 > lo and z0 < hi:
                return True
        return False


def _colour(rng: np.random.Generator, base: Sequence[float], spread: float) -> Colour:
    c = np.clip(np.asarray(base, dtype=float) + rng.uniform(-spread, spread, 3), 0, 255)
    return (float(c[0]), float(c[1]), float(c[2]))


def build_world(seed: int, length: float, classes: Sequence[str] = SCENE_CLASSES, world_id: int = 0) -> World:
    """Place layout and roadside dressing of one route, from the seed alone."""
    rng = np.random.default_rng([seed, world_id, 0x5EED])
    places: list[Place] = []
    order: list[str] = []
    position = 18.0 + LABEL_FAR_M
    while True:
        if not order:
            order = [str(c) for c in rng.permutation(np.array(classes))]
        cls = order.pop(0)
        if cls == "roundabout":
            size, turn = float(rng.uniform(4.0, 6.5)), float(rng.choice([-90.0, 0.0, 90.0]))
        elif cls == "pedestrian_crossing":
            size, turn = float(rng.uniform(3.0, 4.0)), 0.0
        elif cls == "t_junction":
            size, turn = float(rng.uniform(7.0, 9.0)), float(rng.choice([-90.0, 90.0]))
        else:
            size, turn = float(rng.uniform(7.0, 9.0)), float(rng.choice([-90.0, 0.0, 0.0, 90.0]))
        place = Place(position, cls, turn, size, _colour(rng, (170, 150, 130), 60), int(rng.integers(0, 4)))
        if position + place.extent > length:
            break
        places.append(place)
        position += place.extent + float(rng.uniform(14.0, 30.0)) + LABEL_FAR_M
    world = World(places, [], [], length, _colour(rng, (92, 92, 96), 8), _colour(rng, (96, 118, 70), 15),
                  _colour(rng, (168, 164, 156), 10))
    for side in (-1, 1):
        z = -10.0
        while z < length + FAR_M:
            width = float(rng.uniform(6.0, 16.0))
            kind = rng.uniform()
            if not world.blocked(z, z + width):
                if kind < 0.62:
                    setback, height = float(rng.uniform(2.0, 8.0)), float(rng.uniform(4.0, 13.0))
                    world.blocks.append(Block(side, z, z + width, setback, height, _colour(rng, (150, 135, 120), 70)))
                elif kind < 0.9:
                    world.blocks.append(Block(side, z + width / 2, z + width / 2, float(rng.uniform(0.5, 3.0)),
                                              float(rng.uniform(4.0, 7.0)), _colour(rng, (60, 110, 50), 25), tree=True))
            z += width + float(rng.uniform(0.0, 4.0))
        z = float(rng.uniform(5.0, 30.0))
        while z < length + FAR_M:
            if not world.blocked(z - 3, z + 5) and rng.uniform() < 0.5:
                world.cars.append(ParkedCar(side, z, _colour(rng, (120, 120, 130), 100)))
            z += float(rng.uniform(15.0, 45.0))
    return world


# ------------------------------------------------------------------------------------ appearance
@dataclass(frozen=True)
class Appearance:
    """Per-traversal conditions: light, colour balance, haze, noise and the camera's mounting."""

    gain: float
    gamma: float
    balance: Colour
    sky_top: Colour
    sky_horizon: Colour
    haze: float
    noise: float
    blur: float
    lateral: float           # metres, + right
    yaw_deg: float
    pitch_deg: float
    height: float
    phase: float             # metres of along-track offset of the first frame

    @classmethod
    def sample(cls, seed: int, traversal: int) -> Appearance:
        rng = np.random.default_rng([seed, traversal, 0xA99E])
        sky = [((70, 130, 220), (190, 215, 240)), ((150, 155, 165), (205, 205, 210)), ((60, 70, 140), (240, 170, 110)),
               ((110, 150, 200), (230, 230, 225))][int(rng.integers(0, 4))]
        return cls(
            gain=float(rng.uniform(0.65, 1.15)), gamma=float(rng.uniform(0.8, 1.25)),
            balance=_colour(rng, (1.0, 1.0, 1.0), 0.12), sky_top=sky[0], sky_horizon=sky[1],
            haze=float(rng.uniform(0.0, 0.55)), noise=float(rng.uniform(2.0, 7.0)), blur=float(rng.uniform(0.0, 0.9)),
            lateral=float(np.clip(rng.normal(0, 0.3), -0.6, 0.6)), yaw_deg=float(np.clip(rng.normal(0, 1.5), -3, 3)),
            pitch_deg=float(np.clip(rng.normal(0, 1.0), -2, 2)), height=float(rng.uniform(1.35, 1.5)),
            phase=float(rng.uniform(0.0, STEP_M)),
        )


# -------------------------------------------------------------------------------------- renderer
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


# ------------------------------------------------------------------------------------- odometry
def odometry_track(world: World, positions: np.ndarray, lateral: float) -> np.ndarray:
    """ENU points [N, 3] of route positions: straight road that turns smoothly after places."""
    grid = np.arange(0.0, float(positions.max()) + 2.0, 0.1)
    heading = np.zeros_like(grid)
    for place in world.places:
        start = place.position + place.extent * 0.5
        ramp = np.clip((grid - start) / 12.0, 0.0, 1.0)
        heading += math.radians(place.turn_deg) * ramp
    step = np.diff(grid, prepend=grid[0])
    xs = np.cumsum(step * np.cos(heading))
    ys = np.cumsum(step * np.sin(heading))
    x = np.interp(positions, grid, xs)
    y = np.interp(positions, grid, ys)
    h = np.interp(positions, grid, heading)
    # the lane offset of this traversal, to the right of the direction of travel
    return np.stack([x + lateral * np.sin(h), y - lateral * np.cos(h), np.zeros_like(x)], axis=1)


# -------------------------------------------------------------------------------------- writing
@dataclass(frozen=True)
class SynthConfig:
    out: Path
    traversals: int = 3
    frames: int = 150
    seed: int = 7
    size: tuple[int, int] = (320, 240)
    compressed: bool = True
    jpeg_quality: int = 85
    references_per_class: int = 8
    storage: str = "mcap"
    overwrite: bool = False

    def validate(self) -> None:
        if self.traversals < 1:
            raise ValueError("--traversals must be at least 1")
        if self.frames < 10:
            raise ValueError("--frames must be at least 10 (a route shorter than one place)")
        if self.size[0] < 32 or self.size[1] < 24:
            raise ValueError(f"--size {self.size[0]}x{self.size[1]} is too small (at least 32x24)")
        if self.references_per_class < 1:
            raise ValueError("--references-per-class must be at least 1")


def route_length(frames: int) -> float:
    return frames * STEP_M + STEP_M


def traversal_frames(world: World, appearance: Appearance, frames: int) -> Iterator[tuple[int, float, str]]:
    """(frame index, route position, label) of one traversal."""
    for i in range(frames):
        s = appearance.phase + i * STEP_M
        yield i, s, world.label_at(s)


def write_traversal(config: SynthConfig, world: World, index: int, progress: Any = None) -> dict[str, int]:
    """One traversal's bag and labels.csv; returns counts per class."""
    from dmc_mapping.datasets.bag_io import BagWriter
    from dmc_mapping.datasets.labels import write_labels

    appearance = Appearance.sample(config.seed, index)
    path = config.out / f"traversal_{index}"
    frames = list(traversal_frames(world, appearance, config.frames))
    positions = np.array([s for _, s, _ in frames])
    track = odometry_track(world, positions, appearance.lateral)
    yaws = headings_from_track(track)
    counts: dict[str, int] = {}
    speed = STEP_M * 1e9 / FRAME_PERIOD_NS
    with BagWriter(path, storage=config.storage, compressed=config.compressed, jpeg_quality=config.jpeg_quality) as bag:
        for (i, s, label), point, yaw in zip(frames, track, yaws, strict=True):
            stamp = EPOCH_NS + index * TRAVERSAL_SPACING_NS + i * FRAME_PERIOD_NS
            rng = np.random.default_rng([config.seed, index, i, 0xF4A3])
            image = render_frame(world, appearance, s, config.size, rng)
            bag.write_odometry(stamp, (float(point[0]), float(point[1]), 0.0), yaw_to_quaternion(float(yaw)), "map", speed)
            bag.write_label(stamp, label)
            bag.write_image(stamp, image)
            counts[label] = counts.get(label, 0) + 1
            if progress is not None:
                progress.update(1)
    write_labels(path / "labels.csv", [(i, label) for i, _, label in frames], key="frame")
    return counts


def write_references(config: SynthConfig, progress: Any = None) -> dict[str, int]:
    """``scene_classes/<class>/*.png`` from a held-out world and appearance (never a bag frame)."""
    import cv2

    ref_frames = max(config.frames, 60 * len(SCENE_CLASSES))
    world = build_world(config.seed, route_length(ref_frames), world_id=1)
    per_class: dict[str, list[float]] = {c: [] for c in ALL_CLASSES}
    s = 0.0
    while s < route_length(ref_frames) - STEP_M:
        per_class[world.label_at(s)].append(s)
        s += STEP_M / 2
    out = config.out / "scene_classes"
    written: dict[str, int] = {}
    for c_index, cls in enumerate(ALL_CLASSES):
        candidates = per_class[cls]
        if not candidates:
            continue
        folder = out / cls
        folder.mkdir(parents=True, exist_ok=True)
        n = min(config.references_per_class, len(candidates))
        picks = np.linspace(0, len(candidates) - 1, n).round().astype(int)
        for k, pick in enumerate(picks):
            # each reference gets its own conditions, all different from the bags' traversals
            appearance = Appearance.sample(config.seed, 1000 + 97 * c_index + k)
            rng = np.random.default_rng([config.seed, 1000, c_index, k])
            image = render_frame(world, appearance, candidates[int(pick)], config.size, rng)
            ok, buf = cv2.imencode(".png", cv2.cvtColor(image, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_PNG_COMPRESSION, 9])
            if not ok:
                raise RuntimeError("PNG encoding failed")
            (folder / f"{cls}_{k:02d}.png").write_bytes(buf.tobytes())
            if progress is not None:
                progress.update(1)
        written[cls] = n
    return written


def prepare_output(out: Path, overwrite: bool) -> None:
    """Refuse to mix with an earlier run unless ``overwrite``; then remove what synth writes."""
    ours = sorted(out.glob("traversal_*")) + ([out / "scene_classes"] if (out / "scene_classes").exists() else [])
    if ours and not overwrite:
        raise FileExistsError(f"{out} already holds {ours[0].name} (use --overwrite to regenerate)")
    for path in ours:
        shutil.rmtree(path) if path.is_dir() else path.unlink()
    out.mkdir(parents=True, exist_ok=True)


def generate(config: SynthConfig, show_progress: bool = True) -> dict[str, dict[str, int]]:
    """Write every traversal and the reference classes; returns class counts per output."""
    from tqdm import tqdm

    config.validate()
    prepare_output(config.out, config.overwrite)
    world = build_world(config.seed, route_length(config.frames))
    total = config.traversals * config.frames + config.references_per_class * len(ALL_CLASSES)
    summary: dict[str, dict[str, int]] = {}
    with tqdm(total=total, desc="synth", unit="frame", disable=not show_progress) as bar:
        for k in range(config.traversals):
            summary[f"traversal_{k}"] = write_traversal(config, world, k, bar)
        summary["scene_classes"] = write_references(config, bar)
    return summary


# ------------------------------------------------------------------------------------------ CLI
def parse_size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"size {text!r} is not WIDTHxHEIGHT") from None
    if w <= 0 or h <= 0:
        raise argparse.ArgumentTypeError(f"size {text!r} must be positive")
    return w, h


def add_arguments(parser: argparse.ArgumentParser) -> None:
    d = SynthConfig(Path("."))
    parser.add_argument("--out", type=Path, required=True, help="output folder (traversal_<k>/ bags, scene_classes/)")
    parser.add_argument("--traversals", type=int, default=d.traversals, help="traversals of the route (default %(default)s)")
    parser.add_argument("--frames", type=int, default=d.frames,
                        help="frames per traversal (1.5 m apart) (default %(default)s)")
    parser.add_argument("--seed", type=int, default=d.seed, help="route and appearance seed (default %(default)s)")
    parser.add_argument("--size", type=parse_size, default=d.size, help="image WIDTHxHEIGHT (default 320x240)")
    parser.add_argument("--compressed", action=argparse.BooleanOptionalAction, default=d.compressed,
                        help="JPEG CompressedImage on /camera/image_raw/compressed (default) or raw rgb8 Image")
    parser.add_argument("--jpeg-quality", type=int, default=d.jpeg_quality, help="JPEG quality (default %(default)s)")
    parser.add_argument("--references-per-class", type=int, default=d.references_per_class,
                        help="reference examples per class in scene_classes/ (default %(default)s)")
    parser.add_argument("--storage", choices=("mcap", "sqlite3"), default=d.storage, help="rosbag2 storage (default mcap)")
    parser.add_argument("--overwrite", action="store_true", help="replace an earlier synth output in --out")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    from dmc_mapping.datasets.bag_io import BagError

    config = SynthConfig(out=args.out, traversals=args.traversals, frames=args.frames, seed=args.seed, size=args.size,
                         compressed=args.compressed, jpeg_quality=args.jpeg_quality,
                         references_per_class=args.references_per_class, storage=args.storage, overwrite=args.overwrite)
    try:
        summary = generate(config, show_progress=not args.quiet)
    except (ValueError, FileExistsError, BagError, OSError) as exc:
        print(f"dmc-mapping synth: {exc}", file=sys.stderr)
        return 2
    for name, counts in summary.items():
        print(f"{name}: " + ", ".join(f"{c} {n}" for c, n in sorted(counts.items())))
    return 0
