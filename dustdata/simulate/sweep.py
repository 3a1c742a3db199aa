"""One sweep of returns: surfaces, glass, dust and confounders for every beam at once.

:func:`simulate_returns` works on flat arrays of rays in the world frame and
knows nothing about sensors or packets; :func:`rays_in_world` puts a sensor's
rays where the sensor is (one pose per column when it moves) and
:func:`to_sweep` turns the returns into the sensor's images.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from dustdata.formats.ouster.encode import quantize
from dustdata.frame import LABEL_DUST, LABEL_NONDUST
from dustdata.simulate.dust import optical_depth, place_returns
from dustdata.simulate.scenes import GLASS, Hits, trace

if TYPE_CHECKING:
    import numpy.typing as npt

    from dustdata.formats.ouster.metadata import SensorInfo
    from dustdata.simulate.dust import PuffState
    from dustdata.simulate.scenes import BoxArrays
    from dustdata.simulate.sensor import SensorModel

#: Beyond this the sensor sees nothing (m).
MAX_RANGE_M = 80.0
#: Dust returns are kept off the sensor window and clear of the surface behind them.
DUST_MIN_RANGE_M = 0.6
DUST_GAP_ABS_M = 0.45
DUST_GAP_REL = 0.07
#: Dust beyond this along a beam that hits nothing is not simulated (m).
DUST_MAX_RANGE_M = 40.0
#: Signal photons of a reflectivity-1 target at 1 m.
SIGNAL_GAIN = 120.0
#: Near-normal incidence on glass returns the pane itself (cosine above this).
GLASS_SPECULAR_COS = 0.985
#: Share of oblique glass beams that return a mirror ghost instead of passing clean.
GHOST_SHARE = 0.3
#: A second dust echo lies at least this far behind the first: closer echoes merge into one pulse (m).
SECOND_DUST_MIN_GAP_M = 0.5


@dataclass(frozen=True)
class StaticView:
    """What rays see of the scene's static boxes: traced once per recording for a static sensor."""

    surface: Hits
    pane_t: npt.NDArray[np.float64]  # (N,) glass pane in the way (inf = none)
    pane_cos: npt.NDArray[np.float64]
    pane_reflectivity: npt.NDArray[np.float64]
    ghost_t: npt.NDArray[np.float64]  # (N,) range of a mirror ghost (inf = none)
    ghost_reflectivity: npt.NDArray[np.float64]
    pane_ident: npt.NDArray[np.int64]  # (N,) object id of the pane in the way (-1 = none)


def static_view(
    boxes: BoxArrays,
    origin: npt.NDArray[np.float64],
    direction: npt.NDArray[np.float64],
    ghost_draw: npt.NDArray[np.float64],
) -> StaticView:
    """Trace rays against the static boxes, glass panes and their mirror images.

    ``ghost_draw`` is a fixed uniform draw per pixel: a ghost is where an
    oblique beam through glass mirrors into another surface, and it is there
    in every sweep, as in real recordings.
    """
    count = len(origin)
    opaque = boxes.subset(boxes.kind != GLASS)
    glass = boxes.subset(boxes.kind == GLASS)
    surface = trace(opaque, origin, direction)
    pane_t = np.full(count, np.inf)
    pane_cos = np.zeros(count)
    pane_reflectivity = np.zeros(count)
    ghost_t = np.full(count, np.inf)
    ghost_reflectivity = np.zeros(count)
    pane_ident = np.full(count, -1, dtype=np.int64)
    if len(glass.lo):
        glass_hits = trace(glass, origin, direction)
        through = glass_hits.t < surface.t
        pane_t[through] = glass_hits.t[through]
        pane_cos[through] = np.abs(np.einsum("ij,ij->i", direction[through], glass_hits.normal[through]))
        pane_reflectivity[through] = glass_hits.reflectivity[through]
        pane_ident[through] = glass_hits.ident[through]
        ghost = np.flatnonzero(through & (pane_cos <= GLASS_SPECULAR_COS) & (ghost_draw < GHOST_SHARE))
        if len(ghost):
            normal = glass_hits.normal[ghost].astype(np.float64)
            mirrored = direction[ghost] - 2.0 * np.einsum("ij,ij->i", direction[ghost], normal)[:, None] * normal
            start = origin[ghost] + direction[ghost] * glass_hits.t[ghost, None]
            bounce = trace(opaque, start, mirrored)
            ghost_t[ghost] = glass_hits.t[ghost] + bounce.t
            ghost_reflectivity[ghost] = 0.35 * bounce.reflectivity
    return StaticView(surface, pane_t, pane_cos, pane_reflectivity, ghost_t, ghost_reflectivity, pane_ident)


@dataclass(frozen=True)
class Conditions:
    """What one sweep sees: the static view, movers present, dust puffs, light and echoes.

    ``dust_gap_abs_m`` and ``dust_gap_rel`` keep dust returns that far in front
    of the surface behind them; a recording with dust next to walls and floors
    narrows the gap.

    ``second_dust_share`` (0 = off, the default) lets a dense plume give a
    second dust return: behind the first dust return the beam goes on through
    the optical depth left, which returns again with probability
    ``second_dust_share * (1 - exp(-depth left))``, placed by the same density
    model at least ``second_dust_min_gap_m`` behind the first. It takes a
    second-echo slot from the surface behind when its signal is the stronger.
    """

    view: StaticView
    movers: BoxArrays
    puffs: PuffState
    ambient: float
    echoes: int
    range_noise_m: float = 0.008
    dust_gap_abs_m: float = DUST_GAP_ABS_M
    dust_gap_rel: float = DUST_GAP_REL
    second_dust_share: float = 0.0
    second_dust_min_gap_m: float = SECOND_DUST_MIN_GAP_M


@dataclass(frozen=True)
class Returns:
    """Returns of N rays, nearest first: (E, N) arrays; range 0 = no return."""

    range_m: npt.NDArray[np.float64]
    reflectivity: npt.NDArray[np.float64]
    signal: npt.NDArray[np.float64]
    label: npt.NDArray[np.uint8]
    near_ir: npt.NDArray[np.float64]  # (N,)
    target: npt.NDArray[np.int64]  # (E, N) object id + 1 of the surface returned (0 = dust or no return)


def _signal(reflectivity: npt.NDArray[np.float64], distance: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
    result: npt.NDArray[np.float64] = SIGNAL_GAIN * reflectivity / (np.minimum(distance, 1e6) ** 2 + 1.0)
    return result


def _second_dust(
    conditions: Conditions,
    origin: npt.NDArray[np.float64],
    direction: npt.NDArray[np.float64],
    dust_t: npt.NDArray[np.float64],
    dust_end: npt.NDArray[np.float64],
    surface_signal: npt.NDArray[np.float64],
    rng: np.random.Generator,
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64], npt.NDArray[np.float64]]:
    """Range, reflectivity and signal of a second dust return behind the first (inf range = none).

    The beam goes on through the plume behind its first dust return; the depth
    left there returns again as the first return did, scaled by
    ``second_dust_share``. Where the surface behind echoes stronger (a thin
    veil in front of a bright wall) it keeps the second slot instead.
    """
    count = len(origin)
    second_t = np.full(count, np.inf)
    t_lo = np.where(np.isfinite(dust_t), dust_t, 0.0) + conditions.second_dust_min_gap_m
    room = np.flatnonzero(np.isfinite(dust_t) & (dust_end > t_lo))
    left = optical_depth(conditions.puffs, origin[room], direction[room], t_lo[room], dust_end[room])
    chance = conditions.second_dust_share * -np.expm1(-left)
    echoing = room[(rng.uniform(0.0, 1.0, len(room)) < chance) & (left > 0)]
    if len(echoing):
        placed = place_returns(
            conditions.puffs, origin[echoing], direction[echoing], t_lo[echoing], dust_end[echoing], rng
        )
        second_t[echoing] = np.clip(placed, t_lo[echoing], dust_end[echoing])
    refl = np.clip(rng.lognormal(np.log(6.0), 0.55, count), 1.0, 45.0)
    signal = _signal(refl, second_t) * rng.uniform(0.3, 1.0, count) * 0.5  # dimmed by the dust in front
    second_t = np.where(signal > surface_signal, second_t, np.inf)
    return second_t, refl, signal


def simulate_returns(
    origin: npt.NDArray[np.float64],
    direction: npt.NDArray[np.float64],
    conditions: Conditions,
    rng: np.random.Generator,
) -> Returns:
    """Trace N rays through surfaces, glass and dust; up to ``conditions.echoes`` returns each."""
    count = len(origin)
    view = conditions.view
    hits = view.surface
    if len(conditions.movers.lo):
        hits = hits.nearest(trace(conditions.movers, origin, direction))
    surface_t = np.where(hits.t < MAX_RANGE_M, hits.t, np.inf)
    has_surface = np.isfinite(surface_t)
    surface_refl = hits.reflectivity * rng.lognormal(0.0, 0.08, count)
    cosine = np.abs(np.einsum("ij,ij->i", direction, hits.normal))
    surface_signal = _signal(surface_refl, surface_t) * (0.3 + 0.7 * cosine)
    # dark surfaces (and faint far ones) often give no return at all
    dropout = np.clip((15.0 - surface_refl) / 12.0, 0.0, 0.85) + (surface_signal < 2.0)
    has_surface &= rng.uniform(0.0, 1.0, count) >= dropout
    noise = conditions.range_noise_m + 4e-4 * np.minimum(surface_t, 1e3)
    measured_t = surface_t + rng.normal(0.0, 1.0, count) * noise

    # glass in front of the surface: the pane itself at normal incidence, else a ghost or a clean pass
    through = view.pane_t < surface_t
    specular = through & (view.pane_cos > GLASS_SPECULAR_COS)
    ghost = through & (view.ghost_t < MAX_RANGE_M)
    pane_t = np.where(specular, view.pane_t, np.where(ghost, view.ghost_t, np.inf))
    pane_refl = np.where(specular, view.pane_reflectivity, np.where(ghost, view.ghost_reflectivity, 0.0))
    surface_signal = np.where(through, 0.55 * surface_signal, surface_signal)
    glass_t = np.where(through, view.pane_t, np.inf)

    # dust: depth along the free part of each beam, a return where the dust is, the surface behind dimmed
    dust_t = np.full(count, np.inf)
    depth = np.zeros(count)
    dust_end = np.zeros(count)
    if len(conditions.puffs.mass):
        t_lo = np.full(count, DUST_MIN_RANGE_M)
        finite = np.isfinite(surface_t)
        bounded = np.where(finite, surface_t, 0.0)
        gap = conditions.dust_gap_abs_m + conditions.dust_gap_rel * bounded
        t_hi = np.where(finite, bounded - gap, DUST_MAX_RANGE_M)
        t_hi = np.minimum(t_hi, glass_t - conditions.dust_gap_abs_m)
        t_hi = dust_end = np.maximum(t_hi, t_lo)
        depth = optical_depth(conditions.puffs, origin, direction, t_lo, t_hi)
        dusty = np.flatnonzero((rng.uniform(0.0, 1.0, count) < -np.expm1(-depth)) & (depth > 0))
        if len(dusty):
            placed = place_returns(conditions.puffs, origin[dusty], direction[dusty], t_lo[dusty], t_hi[dusty], rng)
            dust_t[dusty] = np.clip(placed, t_lo[dusty], t_hi[dusty])
        lost = rng.uniform(0.0, 1.0, count) >= np.exp(-0.6 * depth)
        has_surface &= ~lost
        surface_signal = surface_signal * np.exp(-2.0 * depth)
    dust_refl = np.clip(rng.lognormal(np.log(6.0), 0.55, count), 1.0, 45.0)
    dust_signal = _signal(dust_refl, dust_t) * rng.uniform(0.3, 1.0, count)

    surface_echo_t = np.where(has_surface, np.maximum(measured_t, 0.05), np.inf)
    ambient = conditions.ambient * rng.lognormal(0.0, 0.2, count)
    # drawn last, so a recording with the knob on has the same first dust returns as without it
    second_t, second_refl, second_signal = np.full(count, np.inf), np.zeros(count), np.zeros(count)
    if conditions.second_dust_share > 0 and np.isfinite(dust_t).any():
        second_t, second_refl, second_signal = _second_dust(
            conditions, origin, direction, dust_t, dust_end, np.where(has_surface, surface_signal, 0.0), rng
        )
        surface_echo_t = np.where(np.isfinite(second_t), np.inf, surface_echo_t)  # the stronger dust echo took its slot
    candidates_t = np.stack([dust_t, pane_t, surface_echo_t, second_t])
    candidates_refl = np.stack([dust_refl, pane_refl, surface_refl, second_refl])
    candidates_signal = np.stack([dust_signal, _signal(pane_refl, pane_t), surface_signal, second_signal])
    candidates_label = np.array([LABEL_DUST, LABEL_NONDUST, LABEL_NONDUST, LABEL_DUST], dtype=np.uint8)
    no_target = np.zeros(count, dtype=np.int64)
    candidates_target = np.stack([no_target, view.pane_ident + 1, hits.ident + 1, no_target])
    order = np.argsort(candidates_t, axis=0, kind="stable")[: conditions.echoes]
    picked_t = np.take_along_axis(candidates_t, order, axis=0)
    present = np.isfinite(picked_t)
    sky = ~np.isfinite(surface_t) & (direction[:, 2] > 0)
    return Returns(
        range_m=np.where(present, picked_t, 0.0),
        reflectivity=np.where(present, np.take_along_axis(candidates_refl, order, axis=0), 0.0),
        signal=np.where(present, np.take_along_axis(candidates_signal, order, axis=0), 0.0),
        label=np.where(present, candidates_label[order], LABEL_NONDUST).astype(np.uint8),
        near_ir=np.where(sky, 1.6 * ambient, ambient),
        target=np.where(present, np.take_along_axis(candidates_target, order, axis=0), 0),
    )


@dataclass(frozen=True)
class Sweep:
    """One simulated sweep as the sensor's destaggered images (E, H, W) plus its column times."""

    index: int
    frame_id: int
    column_timestamp_ns: npt.NDArray[np.int64]  # (W,) by measurement id
    range_mm: npt.NDArray[np.uint32]
    reflectivity: npt.NDArray[np.uint8]
    signal: npt.NDArray[np.uint16]
    near_ir: npt.NDArray[np.uint16]  # (H, W)
    label: npt.NDArray[np.uint8]
    target: npt.NDArray[np.uint16]  # (E, H, W) object id + 1 (0 = dust or no return)

    def returns(self) -> tuple[npt.NDArray[np.intp], npt.NDArray[np.intp], npt.NDArray[np.intp], npt.NDArray[np.uint8]]:
        """Ring, column, echo and true label of every return (range > 0), echo by echo in image order."""
        echo, ring, column = np.nonzero(self.range_mm)
        return ring, column, echo, self.label[echo, ring, column]

    def targets(self) -> npt.NDArray[np.uint16]:
        """Object id + 1 of every return, in the order of :meth:`returns` (0 = dust)."""
        target: npt.NDArray[np.uint16] = self.target[self.range_mm > 0]
        return target


def rays_in_world(
    sensor: SensorModel, rotation: npt.NDArray[np.float64], translation: npt.NDArray[np.float64]
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
    """Flat (H*W, 3) ray origins and directions for world-from-sensor poses.

    ``rotation`` is (3, 3) or (W, 3, 3) and ``translation`` (3,) or (W, 3): one
    pose per measurement column when the sensor moves during the sweep.
    """
    offset = sensor.offset.reshape(-1, 3)
    direction = sensor.direction.reshape(-1, 3)
    if rotation.ndim == 2:
        return offset @ rotation.T + translation, direction @ rotation.T
    column = sensor.measurement_id.reshape(-1)
    per_ray = rotation[column]
    origin = np.einsum("nij,nj->ni", per_ray, offset) + translation[column]
    return origin, np.einsum("nij,nj->ni", per_ray, direction)


def to_sweep(
    sensor: SensorModel,
    returns: Returns,
    index: int,
    frame_id: int,
    column_timestamp_ns: npt.NDArray[np.int64],
) -> Sweep:
    """Quantize returns into the sensor's images (mm ranges, u8 reflectivity, u16 signal)."""
    shape = (sensor.echoes, sensor.beams, sensor.columns)
    range_mm = np.rint(returns.range_m * 1000.0).reshape(shape)
    range_mm = np.minimum(range_mm, 0x7FFFF).astype(np.uint32)
    return Sweep(
        index=index,
        frame_id=frame_id,
        column_timestamp_ns=column_timestamp_ns,
        range_mm=range_mm,
        reflectivity=np.clip(np.rint(returns.reflectivity), 0, 255).astype(np.uint8).reshape(shape),
        signal=np.clip(np.rint(returns.signal), 0, 0xFFFF).astype(np.uint16).reshape(shape),
        near_ir=np.clip(np.rint(returns.near_ir), 0, 0xFFFF).astype(np.uint16).reshape(shape[1:]),
        label=np.where(range_mm > 0, returns.label.reshape(shape), 0).astype(np.uint8),
        target=np.where(range_mm > 0, returns.target.reshape(shape), 0).astype(np.uint16),
    )


def profile_fields(info: SensorInfo, sweep: Sweep) -> dict[str, npt.NDArray[np.uint64]]:
    """The sweep's images under the field names of ``info``'s profile, as the profile can carry them."""
    fields = {
        "RANGE": sweep.range_mm[0].astype(np.uint64),
        "REFLECTIVITY": sweep.reflectivity[0].astype(np.uint64),
        "SIGNAL": sweep.signal[0].astype(np.uint64),
        "NEAR_IR": sweep.near_ir.astype(np.uint64),
    }
    if len(sweep.range_mm) > 1:
        fields["RANGE2"] = sweep.range_mm[1].astype(np.uint64)
        fields["REFLECTIVITY2"] = sweep.reflectivity[1].astype(np.uint64)
        fields["SIGNAL2"] = sweep.signal[1].astype(np.uint64)
    return {name: quantize(info, name, image) for name, image in fields.items() if info.profile.field(name)}
