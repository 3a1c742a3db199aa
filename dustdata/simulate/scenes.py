"""Scene geometry: axis-aligned boxes with materials, and a ray tracer vectorized over all beams.

Three kinds of box cover the scenes of UCHILE-Dust: solid objects (hit on
their outside), rooms (hit on their inside walls) and glass panes (thin boxes
that pass the beam on and sometimes mirror it). World frame: metres, z up,
ground at z = 0.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    import numpy.typing as npt

SOLID = 0
ROOM = 1
GLASS = 2

#: Rays start this far along before they can hit (their own origin is never a surface).
T_EPSILON = 1e-4
#: A small number standing in for a zero direction component.
TINY = 1e-12


@dataclass(frozen=True, slots=True)
class Box:
    """An axis-aligned box: corners, kind and calibrated reflectivity (0-255)."""

    lo: tuple[float, float, float]
    hi: tuple[float, float, float]
    reflectivity: float
    kind: int = SOLID
    name: str = ""


@dataclass(frozen=True, slots=True)
class Mover:
    """A box (a person, a cart, a machine's moving part) walking from ``start`` to ``end`` between two times (seconds).

    ``t_leave_s`` (default ``t_end_s``) is when it leaves the scene: a person
    who walks in and then stands stays at ``end`` until then; a parked cart
    has ``start == end``. A machine's part (``stroke`` and ``period_s`` set)
    swings from its place by ``stroke`` and back every ``period_s`` after
    ``t_end_s``; it sits ``base_z`` above the ground and stands in for the
    static box named ``replaces`` (the part at rest, as the reference saw it).
    """

    size: tuple[float, float, float]
    start: tuple[float, float]
    end: tuple[float, float]
    t_start_s: float
    t_end_s: float
    reflectivity: float
    name: str = "person"
    t_leave_s: float | None = None
    stroke: tuple[float, float, float] = (0.0, 0.0, 0.0)
    period_s: float = 0.0
    base_z: float = 0.0
    replaces: str = ""

    def box_at(self, t_s: float) -> Box | None:
        """The box at time ``t_s``, or None when the mover is not in the scene."""
        leave = self.t_end_s if self.t_leave_s is None else self.t_leave_s
        if not self.t_start_s <= t_s <= leave:
            return None
        walk_s = self.t_end_s - self.t_start_s
        share = min((t_s - self.t_start_s) / max(walk_s, 1e-9), 1.0) if math.isfinite(walk_s) else 0.0
        swing = 0.0
        if self.period_s > 0 and t_s > self.t_end_s:
            swing = 0.5 * (1.0 - math.cos(2.0 * math.pi * (t_s - self.t_end_s) / self.period_s))
        x = self.start[0] + share * (self.end[0] - self.start[0]) + swing * self.stroke[0]
        y = self.start[1] + share * (self.end[1] - self.start[1]) + swing * self.stroke[1]
        z = self.base_z + swing * self.stroke[2]
        half_x, half_y = self.size[0] / 2, self.size[1] / 2
        return Box(
            (x - half_x, y - half_y, z), (x + half_x, y + half_y, z + self.size[2]), self.reflectivity, SOLID, self.name
        )


@dataclass(frozen=True)
class Scene:
    """Static boxes, movers, where dust is released and how bright the ambient light is.

    The scenes' movers are unscheduled walks; a recording that has a person
    walking through gives the walk its times. ``confounders`` are the people,
    carts and vehicles of a recording with confounders: their times are
    seconds after the end of its lead-in (infinite = always there). ``near_dust_zone`` is where dust is thrown
    next to a wall or the floor.
    """

    name: str
    boxes: tuple[Box, ...]
    sensor_position: tuple[float, float, float]
    dust_zone: tuple[tuple[float, float, float], tuple[float, float, float]]
    ambient: float
    movers: tuple[Mover, ...] = ()
    wind: tuple[float, float, float] = (0.0, 0.0, 0.0)
    outdoor: bool = False
    confounders: tuple[Mover, ...] = ()
    near_dust_zone: tuple[tuple[float, float, float], tuple[float, float, float]] | None = None

    def static_boxes(self) -> BoxArrays:
        """The boxes that never move, as arrays for :func:`trace`."""
        return BoxArrays.of(list(self.boxes))

    def movers_at(self, t_s: float, movers: tuple[Mover, ...] | None = None) -> BoxArrays:
        """The movers' boxes present at ``t_s``; ``ident`` numbers them after the static boxes."""
        chosen = self.movers if movers is None else movers
        present = [(number, mover.box_at(t_s)) for number, mover in enumerate(chosen)]
        kept = [(number, box) for number, box in present if box is not None]
        arrays = BoxArrays.of([box for _, box in kept])
        ident = np.array([len(self.boxes) + number for number, _ in kept], dtype=np.int64)
        return replace(arrays, ident=ident)


@dataclass(frozen=True)
class BoxArrays:
    """Boxes as parallel arrays (K boxes)."""

    lo: npt.NDArray[np.float64]
    hi: npt.NDArray[np.float64]
    kind: npt.NDArray[np.int64]
    reflectivity: npt.NDArray[np.float64]
    ident: npt.NDArray[np.int64]  # (K,) 0-based object id of each box in its scene

    @classmethod
    def of(cls, boxes: list[Box]) -> BoxArrays:
        """Stack a list of boxes (ids in list order)."""
        return cls(
            lo=np.array([box.lo for box in boxes], dtype=np.float64).reshape(-1, 3),
            hi=np.array([box.hi for box in boxes], dtype=np.float64).reshape(-1, 3),
            kind=np.array([box.kind for box in boxes], dtype=np.int64),
            reflectivity=np.array([box.reflectivity for box in boxes], dtype=np.float64),
            ident=np.arange(len(boxes), dtype=np.int64),
        )

    def subset(self, mask: npt.NDArray[np.bool_]) -> BoxArrays:
        """The boxes where ``mask`` holds."""
        return BoxArrays(self.lo[mask], self.hi[mask], self.kind[mask], self.reflectivity[mask], self.ident[mask])


@dataclass(frozen=True)
class Hits:
    """Nearest hit per ray: distance (inf = none), the surface's reflectivity, normal and object id (-1 = none)."""

    t: npt.NDArray[np.float64]
    reflectivity: npt.NDArray[np.float64]
    normal: npt.NDArray[np.float32]
    ident: npt.NDArray[np.int64]

    def nearest(self, other: Hits) -> Hits:
        """Per ray, whichever of the two hits is nearer."""
        closer = other.t < self.t
        return Hits(
            t=np.where(closer, other.t, self.t),
            reflectivity=np.where(closer, other.reflectivity, self.reflectivity),
            normal=np.where(closer[:, None], other.normal, self.normal),
            ident=np.where(closer, other.ident, self.ident),
        )


def no_hits(count: int) -> Hits:
    """Hits of rays that meet nothing."""
    return Hits(
        np.full(count, np.inf), np.zeros(count), np.zeros((count, 3), dtype=np.float32), np.full(count, -1, np.int64)
    )


#: Rays per block in :func:`trace`: the (block, boxes) arrays stay in cache.
RAY_BLOCK = 4096


def trace(boxes: BoxArrays, origin: npt.NDArray[np.float64], direction: npt.NDArray[np.float64]) -> Hits:
    """Nearest intersection of N rays with K boxes (slab method, vectorized over rays and boxes)."""
    count = len(origin)
    if len(boxes.lo) == 0:
        return no_hits(count)
    if count <= RAY_BLOCK:
        return _trace_block(boxes, origin, direction)
    blocks = [
        _trace_block(boxes, origin[start : start + RAY_BLOCK], direction[start : start + RAY_BLOCK])
        for start in range(0, count, RAY_BLOCK)
    ]
    return Hits(
        t=np.concatenate([block.t for block in blocks]),
        reflectivity=np.concatenate([block.reflectivity for block in blocks]),
        normal=np.concatenate([block.normal for block in blocks]),
        ident=np.concatenate([block.ident for block in blocks]),
    )


def _trace_block(boxes: BoxArrays, origin: npt.NDArray[np.float64], direction: npt.NDArray[np.float64]) -> Hits:
    count = len(origin)
    safe = np.where(np.abs(direction) < TINY, TINY, direction)
    inverse = (1.0 / safe).astype(np.float32)
    start = origin.astype(np.float32)
    lo = boxes.lo.astype(np.float32)
    hi = boxes.hi.astype(np.float32)
    t_near = np.full((count, len(lo)), -np.inf, dtype=np.float32)
    t_far = np.full((count, len(lo)), np.inf, dtype=np.float32)
    for axis in range(3):
        t_lo = (lo[None, :, axis] - start[:, axis, None]) * inverse[:, axis, None]
        t_hi = (hi[None, :, axis] - start[:, axis, None]) * inverse[:, axis, None]
        np.maximum(t_near, np.minimum(t_lo, t_hi), out=t_near)
        np.minimum(t_far, np.maximum(t_lo, t_hi), out=t_far)
    overlaps = t_near <= t_far
    room = (boxes.kind == ROOM)[None, :]
    from_outside = overlaps & ~room & (t_near > T_EPSILON)
    from_inside = overlaps & room & (t_near <= T_EPSILON) & (t_far > T_EPSILON)
    t_hit = np.where(from_outside, t_near, np.where(from_inside, t_far, np.float32(np.inf)))
    index = np.argmin(t_hit, axis=1)
    t = t_hit[np.arange(count), index].astype(np.float64)
    hit = np.isfinite(t)
    point = origin + direction * np.where(hit, t, 0.0)[:, None]
    faces = np.concatenate([np.abs(point - boxes.lo[index]), np.abs(point - boxes.hi[index])], axis=1)
    face = np.argmin(faces, axis=1)
    normal = np.zeros((count, 3), dtype=np.float32)
    normal[np.arange(count), face % 3] = np.where(face < 3, -1.0, 1.0)
    normal[~hit] = 0.0
    return Hits(
        t=t,
        reflectivity=np.where(hit, boxes.reflectivity[index], 0.0),
        normal=normal,
        ident=np.where(hit, boxes.ident[index], -1),
    )


# --------------------------------------------------------------------------- the scenes


def person(start: tuple[float, float], end: tuple[float, float], reflectivity: float) -> Mover:
    """A person's walk across a scene, not yet scheduled (a recording sets its times)."""
    return Mover((0.45, 0.3, 1.75), start, end, math.inf, -math.inf, reflectivity)


#: Reflectivity of bright clothing (a hi-vis vest), dark clothing and a dark cart; dust's is about 6.
BRIGHT = 140.0
DARK = 7.0
#: The lab's rock breaker boom and hammer at rest (the reference sees them there; with confounders they move).
BOOM = Box((3.6, 0.5, 2.0), (5.6, 0.7, 2.2), 70.0, SOLID, "breaker boom")
HAMMER = Box((5.4, 0.45, 0.8), (5.7, 0.75, 2.0), 6.0, SOLID, "breaker hammer (dark)")
#: Size of a person and of a pushed cart (m).
PERSON_SIZE = (0.45, 0.3, 1.75)
CART_SIZE = (0.9, 0.6, 0.9)


def walker(
    start: tuple[float, float], end: tuple[float, float], reflectivity: float, t_s: tuple[float, float], name: str
) -> Mover:
    """A confounder walking across (times: seconds after the lead-in)."""
    return Mover(PERSON_SIZE, start, end, t_s[0], t_s[1], reflectivity, name)


def stander(start: tuple[float, float], end: tuple[float, float], t_s: tuple[float, float]) -> Mover:
    """A dark-clad person who walks in and then stands still until the recording ends."""
    return Mover(PERSON_SIZE, start, end, t_s[0], t_s[1], DARK, "person standing (dark)", math.inf)


def cart(start: tuple[float, float], end: tuple[float, float], t_s: tuple[float, float]) -> Mover:
    """A dark cart pushed across."""
    return Mover(CART_SIZE, start, end, t_s[0], t_s[1], DARK, "cart (dark)")


def parked(centre: tuple[float, float], size: tuple[float, float, float], name: str) -> Mover:
    """A dark object that is there for the whole recording (and never in a clean reference)."""
    return Mover(size, centre, centre, -math.inf, math.inf, DARK, name)


def machine_part(box: Box, stroke: tuple[float, float, float], period_s: float, t_s: float) -> Mover:
    """The static ``box`` set moving: it swings by ``stroke`` and back every ``period_s`` from ``t_s`` on."""
    centre = ((box.lo[0] + box.hi[0]) / 2, (box.lo[1] + box.hi[1]) / 2)
    size = (box.hi[0] - box.lo[0], box.hi[1] - box.lo[1], box.hi[2] - box.lo[2])
    return Mover(
        size,
        centre,
        centre,
        -math.inf,
        t_s,
        box.reflectivity,
        f"{box.name.split(' (')[0]} (moving)",
        math.inf,
        stroke=stroke,
        period_s=period_s,
        base_z=box.lo[2],
        replaces=box.name,
    )


def lab_room() -> Scene:
    """Interior 1: a concrete lab with a rock breaker in the middle and a glass partition."""
    concrete = 45.0
    boxes = (
        Box((-6.0, -4.0, 0.0), (8.0, 5.0, 3.5), concrete, ROOM, "room"),
        Box((3.0, 0.0, 0.0), (4.2, 1.2, 1.0), 70.0, SOLID, "breaker pedestal"),
        Box((3.4, 0.4, 1.0), (3.8, 0.8, 2.2), 70.0, SOLID, "breaker column"),
        BOOM,
        HAMMER,
        Box((4.8, -0.6, 0.0), (6.4, 1.6, 0.6), 30.0, SOLID, "rock pile"),
        Box((-3.0, -3.5, 0.8), (-2.99, 0.5, 2.8), 150.0, GLASS, "glass partition"),
        Box((-5.5, -3.0, 0.0), (-4.5, -1.0, 1.8), 90.0, SOLID, "cabinet behind glass"),
        Box((0.5, 3.6, 0.0), (3.5, 4.6, 0.9), 80.0, SOLID, "workbench"),
        Box((-1.0, -3.9, 0.0), (2.0, -3.2, 2.0), 110.0, SOLID, "shelves"),
        Box((1.0, -2.0, 0.0), (2.2, -1.0, 0.02), 5.0, SOLID, "rubber mat (dark)"),
    )
    walk = person((6.5, 3.5), (6.5, -3.0), 25.0)
    return Scene(
        name="lab-room",
        boxes=boxes,
        sensor_position=(0.0, 0.0, 1.3),
        dust_zone=((1.5, -2.0, 0.8), (3.0, 2.5, 1.6)),
        ambient=40.0,
        movers=(walk,),
        wind=(0.05, 0.02, 0.0),
        confounders=(
            walker((5.5, 3.5), (5.5, -3.0), BRIGHT, (0.5, 5.5), "person walking (bright)"),
            walker((-1.0, -3.0), (2.5, 3.0), DARK, (1.0, 6.0), "person walking (dark)"),
            cart((-4.5, 2.5), (0.5, 2.5), (1.0, 5.0)),
            stander((7.0, -2.0), (4.5, -2.0), (0.3, 2.3)),
            machine_part(BOOM, (0.0, 1.0, 0.0), 3.0, 0.5),  # the breaker's boom swings the hammer aside
            machine_part(HAMMER, (0.0, 1.0, -0.3), 3.0, 0.5),  # ... and the hammer strikes
        ),
        near_dust_zone=((6.9, -2.5, 0.3), (7.5, 2.0, 1.2)),
    )


def lab_hall() -> Scene:
    """Interior 2: a long hall of the lab with crates, a rock heap and a glass wall on one side."""
    concrete = 50.0
    boxes = (
        Box((-10.0, -3.0, 0.0), (12.0, 3.5, 3.2), concrete, ROOM, "hall"),
        Box((-6.0, 3.0, 0.6), (2.0, 3.01, 3.0), 150.0, GLASS, "glass wall"),
        Box((-4.0, 1.5, 0.0), (-2.8, 2.6, 1.2), 60.0, SOLID, "crate"),
        Box((5.0, -2.5, 0.0), (7.5, -0.5, 0.9), 28.0, SOLID, "rock heap"),
        Box((6.0, 0.8, 0.0), (7.0, 1.8, 1.6), 75.0, SOLID, "breaker frame"),
        Box((9.0, -2.9, 0.0), (11.8, 3.4, 0.5), 4.0, SOLID, "dark conveyor"),
        Box((-9.5, -2.5, 0.0), (-8.0, 2.5, 2.5), 95.0, SOLID, "lockers"),
    )
    walk = person((-7.0, -1.8), (8.5, -1.8), 22.0)
    return Scene(
        name="lab-hall",
        boxes=boxes,
        sensor_position=(0.0, 0.0, 1.1),
        dust_zone=((1.5, -1.5, 0.6), (4.0, 1.5, 1.5)),
        ambient=55.0,
        movers=(walk,),
        wind=(0.08, 0.0, 0.0),
        confounders=(
            walker((-6.0, -2.2), (-1.0, -2.2), BRIGHT, (0.5, 4.3), "person walking (bright)"),
            walker((8.0, 2.5), (3.0, 2.5), DARK, (1.0, 4.8), "person walking (dark)"),
            cart((-3.0, -1.0), (1.0, -1.0), (1.0, 4.5)),
            stander((10.0, 0.0), (7.8, -0.2), (0.2, 2.2)),
        ),
        near_dust_zone=((2.0, -2.7, 0.3), (5.0, -2.3, 1.0)),
    )


def courtyard() -> Scene:
    """Exterior 1: a courtyard with a wall near the sensor, buildings around and open sky."""
    boxes = (
        Box((-60.0, -60.0, -1.0), (60.0, 60.0, 0.0), 25.0, SOLID, "ground"),
        Box((-2.6, -6.0, 0.0), (-2.2, 6.0, 2.8), 55.0, SOLID, "wall near the sensor"),
        Box((18.0, -20.0, 0.0), (30.0, 20.0, 12.0), 60.0, SOLID, "building east"),
        Box((-20.0, 15.0, 0.0), (15.0, 25.0, 9.0), 65.0, SOLID, "building north"),
        Box((4.0, -9.0, 0.0), (8.0, -7.0, 1.5), 12.0, SOLID, "parked vehicle"),
        Box((9.0, 6.0, 0.0), (9.6, 6.6, 4.0), 20.0, SOLID, "tree trunk"),
    )
    walk = person((14.0, 8.0), (12.0, -12.0), 30.0)
    return Scene(
        name="courtyard",
        boxes=boxes,
        sensor_position=(0.0, 0.0, 1.4),
        dust_zone=((2.0, -3.0, 0.8), (5.0, 3.0, 1.6)),
        ambient=600.0,
        movers=(walk,),
        wind=(0.5, 0.25, 0.0),
        outdoor=True,
        confounders=(
            walker((6.0, 6.0), (6.0, -1.0), BRIGHT, (0.5, 5.9), "person walking (bright)"),
            walker((10.0, -4.0), (4.0, -4.0), DARK, (1.0, 5.6), "person walking (dark)"),
            cart((3.0, 5.0), (8.0, 5.0), (1.0, 5.0)),
            stander((12.0, 2.0), (8.5, 2.0), (0.2, 2.9)),
        ),
        near_dust_zone=((-2.0, -2.0, 0.4), (-1.7, 2.0, 1.2)),
    )


def open_yard() -> Scene:
    """Exterior 2: an open yard by a building, with a fence line and open sky."""
    boxes = (
        Box((-60.0, -60.0, -1.0), (60.0, 60.0, 0.0), 22.0, SOLID, "ground"),
        Box((-12.0, 3.0, 0.0), (12.0, 12.0, 6.0), 58.0, SOLID, "building"),
        Box((-25.0, -15.0, 0.0), (25.0, -14.8, 2.0), 35.0, SOLID, "fence"),
        Box((6.0, -4.0, 0.0), (9.0, -2.0, 2.2), 50.0, SOLID, "container"),
        Box((-8.0, -6.0, 0.0), (-6.5, -4.5, 0.8), 7.0, SOLID, "dark tarp heap"),
    )
    walk = person((-12.0, -9.0), (12.0, -9.0), 28.0)
    return Scene(
        name="open-yard",
        boxes=boxes,
        sensor_position=(0.0, 0.0, 1.5),
        dust_zone=((1.5, -3.0, 0.8), (4.5, 1.5, 1.6)),
        ambient=900.0,
        movers=(walk,),
        wind=(0.3, -0.6, 0.0),
        outdoor=True,
        confounders=(
            walker((3.0, -6.0), (-3.0, -6.0), BRIGHT, (0.5, 5.1), "person walking (bright)"),
            walker((-5.0, 1.5), (0.0, 1.5), DARK, (1.0, 4.8), "person walking (dark)"),
            cart((-6.0, -2.0), (-1.0, -2.0), (1.0, 5.0)),
            stander((10.0, -7.0), (7.0, -7.0), (0.2, 2.5)),
        ),
        near_dust_zone=((5.4, -3.8, 0.3), (5.8, -2.2, 1.2)),
    )


def open_field() -> Scene:
    """Carén: flat terrain and a benched quarry face ahead of the robot."""
    boxes = (
        Box((-150.0, -150.0, -1.0), (150.0, 150.0, 0.0), 24.0, SOLID, "terrain"),
        Box((26.0, -40.0, 0.0), (70.0, 40.0, 4.0), 32.0, SOLID, "quarry bench 1"),
        Box((31.0, -40.0, 0.0), (70.0, 40.0, 8.0), 30.0, SOLID, "quarry bench 2"),
        Box((36.0, -40.0, 0.0), (70.0, 40.0, 12.0), 34.0, SOLID, "quarry bench 3"),
        Box((10.0, 4.0, 0.0), (11.0, 5.0, 0.7), 28.0, SOLID, "boulder"),
        Box((16.0, -6.0, 0.0), (17.5, -4.8, 1.0), 26.0, SOLID, "boulder"),
        Box((4.0, 3.0, 0.0), (5.0, 3.8, 1.0), 60.0, SOLID, "blower cart"),
    )
    return Scene(
        name="open-field",
        boxes=boxes,
        sensor_position=(0.0, 0.0, 0.0),
        dust_zone=((3.5, 1.5, 0.5), (5.5, 2.5, 0.8)),  # in the robot's frame: ahead, to the left
        ambient=1200.0,
        wind=(0.3, -0.5, 0.0),
        outdoor=True,
        confounders=(
            parked((6.0, -2.5), CART_SIZE, "parked cart (dark)"),
            parked((9.0, -4.5), (3.0, 1.8, 1.5), "parked vehicle (dark)"),
            walker((7.0, 5.0), (7.0, -4.0), DARK, (0.5, 7.4), "person walking (dark)"),
            walker((3.0, -5.0), (10.0, -5.0), BRIGHT, (0.5, 5.9), "person walking (bright)"),
        ),
        near_dust_zone=((3.5, -1.0, 0.3), (6.0, 1.0, 0.5)),
    )


SCENES = {
    "lab-room": lab_room,
    "lab-hall": lab_hall,
    "courtyard": courtyard,
    "open-yard": open_yard,
    "open-field": open_field,
}
