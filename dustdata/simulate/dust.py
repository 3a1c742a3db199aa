"""Dust plumes as Gaussian puffs, their optical depth along beams, and where dust returns come from.

A release (a handful thrown by hand, an air blower) emits puffs at a point;
each puff drifts with its initial push and the wind, spreads by diffusion,
settles and deposits. The optical depth of a beam segment through a Gaussian
puff has a closed form (an erf), so the depth of every beam through every puff
is one vectorized expression; the dust return is then placed along the beam
where the density is.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    import numpy.typing as npt

    from dustdata.simulate.scenes import Scene

#: Puffs whose central optical depth is below this are ignored.
MIN_CENTRAL_DEPTH = 2e-3
#: Lowest a puff centre sinks (m above ground): dust piles up, it does not go underground.
MIN_HEIGHT_M = 0.25


@dataclass(frozen=True)
class Release:
    """Dust emitted at ``position`` from ``t_start_s`` for ``duration_s``.

    ``mass`` is the total optical cross-section (m^2) of the dust: a puff of
    mass m and width s has optical depth m / (2 pi s^2) through its centre.
    """

    position: tuple[float, float, float]
    t_start_s: float
    duration_s: float
    mass: float
    velocity: tuple[float, float, float] = (0.0, 0.0, 0.5)
    spread_mps: float = 0.6
    puffs_per_s: float = 6.0
    sigma0_m: float = 0.25
    diffusivity: float = 0.08
    settling_mps: float = 0.03
    lifetime_s: float = 8.0


@dataclass(frozen=True)
class Puffs:
    """Every puff of a recording, with what each one needs to be placed at any time."""

    t_release: npt.NDArray[np.float64]  # (P,)
    origin: npt.NDArray[np.float64]  # (P, 3)
    velocity: npt.NDArray[np.float64]  # (P, 3) initial push, decays with JET_DECAY_S
    mass: npt.NDArray[np.float64]
    sigma0: npt.NDArray[np.float64]
    diffusivity: npt.NDArray[np.float64]
    settling: npt.NDArray[np.float64]
    lifetime: npt.NDArray[np.float64]
    wind: npt.NDArray[np.float64]  # (3,)


#: Time constant of the initial push (a thrown handful, the blower's jet) slowing down.
JET_DECAY_S = 0.6


def make_puffs(releases: list[Release], scene: Scene, rng: np.random.Generator) -> Puffs:
    """Turn releases into puffs with their random pushes drawn once, so sweeps stay consistent."""
    parts: dict[str, list[npt.NDArray[np.float64]]] = {
        name: [] for name in Puffs.__dataclass_fields__ if name != "wind"
    }
    for release in releases:
        count = max(1, round(release.duration_s * release.puffs_per_s))
        parts["t_release"].append(release.t_start_s + np.sort(rng.uniform(0.0, release.duration_s, count)))
        parts["origin"].append(np.asarray(release.position, dtype=np.float64) + rng.normal(0.0, 0.1, (count, 3)))
        push = np.asarray(release.velocity, dtype=np.float64) + rng.normal(0.0, release.spread_mps, (count, 3))
        parts["velocity"].append(push)
        parts["mass"].append(release.mass / count * rng.uniform(0.5, 1.5, count))
        parts["sigma0"].append(np.full(count, release.sigma0_m) * rng.uniform(0.8, 1.25, count))
        parts["diffusivity"].append(np.full(count, release.diffusivity))
        parts["settling"].append(np.full(count, release.settling_mps))
        parts["lifetime"].append(np.full(count, release.lifetime_s))
    stacked = {
        name: np.concatenate(values) if values else np.zeros((0, 3) if name in ("origin", "velocity") else 0)
        for name, values in parts.items()
    }
    return Puffs(wind=np.asarray(scene.wind, dtype=np.float64), **stacked)


@dataclass(frozen=True)
class PuffState:
    """Puffs alive at one instant: centres (P, 3), widths and masses."""

    centre: npt.NDArray[np.float64]
    sigma: npt.NDArray[np.float64]
    mass: npt.NDArray[np.float64]

    @property
    def central_depth(self) -> npt.NDArray[np.float64]:
        """Optical depth through each puff's centre."""
        return self.mass / (2.0 * np.pi * self.sigma**2)


def puffs_at(puffs: Puffs, t_s: float) -> PuffState:
    """Where the puffs are at ``t_s``, keeping only those that still matter."""
    age = t_s - puffs.t_release
    alive = age > 0
    age = age[alive]
    travel = puffs.velocity[alive] * (JET_DECAY_S * (1.0 - np.exp(-age / JET_DECAY_S)))[:, None]
    centre = puffs.origin[alive] + travel + puffs.wind[None, :] * age[:, None]
    centre[:, 2] = np.maximum(centre[:, 2] - puffs.settling[alive] * age, MIN_HEIGHT_M)
    sigma = np.sqrt(puffs.sigma0[alive] ** 2 + 2.0 * puffs.diffusivity[alive] * age)
    mass = puffs.mass[alive] * np.exp(-age / puffs.lifetime[alive])
    state = PuffState(centre=centre, sigma=sigma, mass=mass)
    keep = state.central_depth > MIN_CENTRAL_DEPTH
    return PuffState(centre=centre[keep], sigma=sigma[keep], mass=mass[keep])


#: Slope of the logistic stand-in for the normal CDF (max error 0.01, exactly invertible).
LOGISTIC_SLOPE = 1.702


def normal_cdf(x: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
    """Logistic approximation of the standard normal CDF: a few times faster than erf."""
    result: npt.NDArray[np.float64] = 1.0 / (1.0 + np.exp(-LOGISTIC_SLOPE * np.clip(x, -30.0, 30.0)))
    return result


def normal_quantile(p: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
    """Inverse of :func:`normal_cdf`."""
    result: npt.NDArray[np.float64] = np.log(p / (1.0 - p)) / LOGISTIC_SLOPE
    return result


#: Rays per block in :func:`optical_depth`: (block, puffs) arrays stay in cache, about five times faster.
RAY_BLOCK = 2048


@dataclass(frozen=True)
class DepthTerms:
    """Per (ray, puff): where along the ray the puff centre passes, CDF bounds and segment depth."""

    along: npt.NDArray[np.float64]  # (N, P) distance along the ray of closest approach
    cdf_lo: npt.NDArray[np.float64]
    cdf_hi: npt.NDArray[np.float64]
    depth: npt.NDArray[np.float64]  # (N, P)


def depth_terms(
    state: PuffState,
    origin: npt.NDArray[np.float64],
    direction: npt.NDArray[np.float64],
    t_lo: npt.NDArray[np.float64],
    t_hi: npt.NDArray[np.float64],
) -> DepthTerms:
    """Optical depth of each ray segment ``[t_lo, t_hi]`` through each puff (closed form)."""
    along = direction @ state.centre.T - np.einsum("ij,ij->i", origin, direction)[:, None]
    offset_sq = (
        np.einsum("ij,ij->i", origin, origin)[:, None]
        - 2.0 * origin @ state.centre.T
        + np.einsum("ij,ij->i", state.centre, state.centre)[None, :]
        - along**2
    )
    inverse_sigma = 1.0 / state.sigma[None, :]
    cdf_lo = normal_cdf((t_lo[:, None] - along) * inverse_sigma)
    cdf_hi = normal_cdf((t_hi[:, None] - along) * inverse_sigma)
    weight = np.exp(np.maximum(offset_sq, 0.0) * (-0.5 * inverse_sigma**2))
    depth = state.central_depth[None, :] * weight * np.maximum(cdf_hi - cdf_lo, 0.0)
    return DepthTerms(along=along, cdf_lo=cdf_lo, cdf_hi=cdf_hi, depth=depth)


def optical_depth(
    state: PuffState,
    origin: npt.NDArray[np.float64],
    direction: npt.NDArray[np.float64],
    t_lo: npt.NDArray[np.float64],
    t_hi: npt.NDArray[np.float64],
) -> npt.NDArray[np.float64]:
    """Total optical depth of each ray segment ``[t_lo, t_hi]`` through all puffs, in cache-sized blocks."""
    total = np.zeros(len(origin))
    for start in range(0, len(origin), RAY_BLOCK):
        block = slice(start, start + RAY_BLOCK)
        total[block] = depth_terms(state, origin[block], direction[block], t_lo[block], t_hi[block]).depth.sum(axis=1)
    return total


def place_returns(
    state: PuffState,
    origin: npt.NDArray[np.float64],
    direction: npt.NDArray[np.float64],
    t_lo: npt.NDArray[np.float64],
    t_hi: npt.NDArray[np.float64],
    rng: np.random.Generator,
) -> npt.NDArray[np.float64]:
    """Distance of a dust return on each ray: a puff by its depth share, then by its density along the ray."""
    terms = depth_terms(state, origin, direction, t_lo, t_hi)
    cumulative = np.cumsum(terms.depth, axis=1)
    pick = rng.uniform(0.0, 1.0, len(origin)) * cumulative[:, -1]
    puff = np.minimum((cumulative < pick[:, None]).sum(axis=1), terms.depth.shape[1] - 1)
    rows = np.arange(len(origin))
    lo = terms.cdf_lo[rows, puff]
    hi = terms.cdf_hi[rows, puff]
    quantile = np.clip(lo + rng.uniform(0.0, 1.0, len(origin)) * (hi - lo), 1e-9, 1 - 1e-9)
    t: npt.NDArray[np.float64] = terms.along[rows, puff] + state.sigma[puff] * normal_quantile(quantile)
    return t
