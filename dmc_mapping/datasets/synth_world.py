"""The route and its traversals for ``dmc-mapping synth``: the world model, with no pixels and no bags.

A road passes the St. Lucia scene classes (pedestrian crossing, roundabout, four-way junction,
T-junction) with plain road (``undefined``) between them; ``build_world`` lays out the places and
the roadside dressing from the seed alone, ``Appearance`` draws one traversal's conditions (light,
colour balance, haze, noise, camera mounting), and ``odometry_track`` turns the "unrolled"
straight road that the renderer draws into the track a vehicle would drive, turning at junctions
and roundabouts. Everything derives from the seed through fixed-order numpy generators.
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Sequence
from dataclasses import dataclass

import numpy as np

SCENE_CLASSES = ("pedestrian_crossing", "roundabout", "four_way_junction", "t_junction")
UNDEFINED = "undefined"
ALL_CLASSES = (*SCENE_CLASSES, UNDEFINED)

STEP_M = 1.5                               # metres per frame (15 m/s at the 10 Hz camera of synth)
LABEL_NEAR_M = 0.0                         # a frame shows place P as its class while 0 <= P - s <= LABEL_FAR_M
LABEL_FAR_M = 22.0
ROAD_HALF = 5.0                            # kerb to centre line: a 3.5 m lane and a parking strip
LANE_HALF = 3.5
WALK = 2.5                                 # footpath width
FAR_M = 160.0                              # the camera's view distance; the roadside is dressed this far past the end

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


# ------------------------------------------------------------------------------- route positions
def route_length(frames: int) -> float:
    return frames * STEP_M + STEP_M


def traversal_frames(world: World, appearance: Appearance, frames: int) -> Iterator[tuple[int, float, str]]:
    """(frame index, route position, label) of one traversal."""
    for i in range(frames):
        s = appearance.phase + i * STEP_M
        yield i, s, world.label_at(s)
