"""Classical dust filters: each marks the points of one frame that it takes for dust.

- ROR, radius outlier removal: dust when a point has fewer than ``n`` other points within ``radius``.
- SOR, statistical outlier removal: dust when a point's mean distance to its ``k`` nearest points
  is more than ``std_ratio`` standard deviations above the frame's mean of that distance.
- DROR, dynamic radius outlier removal (Charron et al. 2018): ROR with the radius
  ``max(r_min, beta * r * alpha)`` growing with the point's range r.
- LIOR, low-intensity outlier removal (Park et al. 2020): dust when the intensity is below ``mu``
  and the point has fewer than ``n`` neighbours within ``radius``.
- LIDROR (Afzalaghaeinaeini et al., Sensors 2022, 22(11), 4051): dust when the intensity is below
  ``mu`` and the point has fewer than ``n`` neighbours within ``max(r_min, phi * r * alpha)``.
- prelabel: the build's own pre-label (``prelabel_score`` above 0.5).

r is the point's distance from the sensor origin, alpha the sensor's angular resolution
(0.006134 rad, an OS0 with 1024 columns). Neighbours are the frame's other points (both echoes)
at a distance of at most the radius.

"Fewer than n neighbours within a radius" is answered with a k-nearest-neighbour query bounded by
the largest radius: a point has at least n neighbours within its radius exactly when its
(n+1)-th nearest point (itself the first) is no farther than that radius. One query for the
largest n and radius of a grid answers every combination (:meth:`PointCloud.reserve`), and
bounded queries are several times faster than counting neighbours with ``query_ball_point``.
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from typing import TYPE_CHECKING, Any, ClassVar

import numpy as np
from scipy.spatial import cKDTree

from dustdata.poses import frame_xyz

if TYPE_CHECKING:
    from collections.abc import Iterable

    import numpy.typing as npt

    from dustdata.frame import Frame

    #: One radius for every point, or each point's own.
    Radius = npt.NDArray[np.float64] | float

#: Angular resolution of an Ouster OS0 with 1024 columns, radians (the LIDROR paper's alpha).
ANGULAR_RESOLUTION_RAD = 0.006134
#: Pre-label scores above this are dust (``steps/prelabel.py``: confident decisions sit on their side).
PRELABEL_THRESHOLD = 0.5


@dataclass(frozen=True, slots=True)
class NeighbourQuery:
    """The k nearest points (each point itself first) within ``bound_m``, for the ``wanted`` points."""

    k: int
    bound_m: float
    wanted: npt.NDArray[np.bool_]

    def covers(self, other: NeighbourQuery) -> bool:
        """True when this query's answer also answers ``other``."""
        return self.k >= other.k and self.bound_m >= other.bound_m and not np.any(other.wanted & ~self.wanted)

    def union(self, other: NeighbourQuery) -> NeighbourQuery:
        """A query that covers both."""
        return NeighbourQuery(max(self.k, other.k), max(self.bound_m, other.bound_m), self.wanted | other.wanted)


class PointCloud:
    """One frame's points as the filters see them, with its k-d tree and last neighbour query kept."""

    def __init__(self, frame: Frame) -> None:
        """Take coordinates, ranges, intensities and pre-label scores from ``frame``."""
        self.xyz = frame_xyz(frame)
        self.range_m: npt.NDArray[np.float64] = np.sqrt(np.einsum("ij,ij->i", self.xyz, self.xyz))
        self.intensity: npt.NDArray[np.float32] = frame.points["intensity"]
        self.prelabel_score: npt.NDArray[np.float32] | None = frame.points.get("prelabel_score")
        self._tree: cKDTree | None = None
        self._query: NeighbourQuery | None = None
        self._distances: npt.NDArray[np.float64] = np.zeros((0, 0))

    @property
    def n_points(self) -> int:
        """Points in the frame."""
        return len(self.xyz)

    def everything(self) -> npt.NDArray[np.bool_]:
        """A mask of every point."""
        return np.ones(self.n_points, dtype=bool)

    def reserve(self, query: NeighbourQuery) -> None:
        """Answer ``query`` now, so that every query it covers is answered from it."""
        if self._query is not None and self._query.covers(query):
            return
        if self._query is not None:
            query = self._query.union(query)
        distances = np.full((self.n_points, query.k), np.inf)
        rows = np.flatnonzero(query.wanted)
        if len(rows) and self.n_points:
            if self._tree is None:
                self._tree = cKDTree(self.xyz, balanced_tree=False)  # builds ~40 % faster, same answers
            k = min(query.k, self.n_points)
            # the bound is exclusive in cKDTree; a hair more keeps points at exactly the radius
            bound = query.bound_m * (1 + 1e-9) + 1e-12
            found, _ = self._tree.query(self.xyz[rows], k=k, distance_upper_bound=bound)
            distances[rows, :k] = np.asarray(found).reshape(len(rows), k)
        self._query, self._distances = query, distances

    def neighbour_distances(self, k: int, bound_m: float, wanted: npt.NDArray[np.bool_]) -> npt.NDArray[np.float64]:
        """Distances (n, k) to each wanted point's 1st..k-th nearest other point (inf beyond ``bound_m``)."""
        self.reserve(NeighbourQuery(k + 1, bound_m, wanted))
        return np.where(wanted[:, np.newaxis], self._distances[:, 1 : k + 1], np.inf)

    def sparse(self, n: int, radius_m: Radius, wanted: npt.NDArray[np.bool_]) -> npt.NDArray[np.bool_]:
        """Wanted points with fewer than ``n`` other points within their radius."""
        if n <= 0 or not wanted.any():
            return np.zeros(self.n_points, dtype=bool)
        nth = self.neighbour_distances(n, _bound(radius_m, wanted), wanted)[:, n - 1]
        result: npt.NDArray[np.bool_] = wanted & (nth > radius_m)
        return result


@dataclass(frozen=True, slots=True)
class DustFilter:
    """A method with its parameters: the neighbour query it needs and its decision."""

    name: ClassVar[str] = ""

    def query(self, cloud: PointCloud) -> NeighbourQuery | None:
        """The neighbour query :meth:`dust` will make (None: none)."""
        del cloud
        return None

    def dust(self, cloud: PointCloud) -> npt.NDArray[np.bool_]:
        """True for the points taken for dust."""
        raise NotImplementedError

    def params(self) -> dict[str, Any]:
        """The parameters by name, in declaration order."""
        return {item.name: getattr(self, item.name) for item in fields(self)}


def _dynamic_radius(cloud: PointCloud, r_min: float, factor: float, alpha: float) -> npt.NDArray[np.float64]:
    radius: npt.NDArray[np.float64] = np.maximum(r_min, factor * cloud.range_m * alpha)
    return radius


def _bound(radius: Radius, wanted: npt.NDArray[np.bool_]) -> float:
    values = np.broadcast_to(np.asarray(radius, dtype=np.float64), wanted.shape)
    return float(np.max(values[wanted])) if wanted.any() else 0.0


@dataclass(frozen=True, slots=True)
class _Sparse(DustFilter):
    """Dust: a candidate point with fewer than n other points within its radius."""

    def neighbourhood(self, cloud: PointCloud) -> tuple[int, Radius, npt.NDArray[np.bool_]]:
        """(n, the radius of every point, the candidates)."""
        raise NotImplementedError

    def query(self, cloud: PointCloud) -> NeighbourQuery | None:
        """The n+1 nearest points of each candidate within the largest radius."""
        n, radius, wanted = self.neighbourhood(cloud)
        return NeighbourQuery(n + 1, _bound(radius, wanted), wanted)

    def dust(self, cloud: PointCloud) -> npt.NDArray[np.bool_]:
        """Candidates whose n-th nearest other point is farther than their radius."""
        n, radius, wanted = self.neighbourhood(cloud)
        return cloud.sparse(n, radius, wanted)


@dataclass(frozen=True, slots=True)
class Ror(_Sparse):
    """Radius outlier removal: fewer than ``n`` neighbours within ``radius`` metres."""

    name: ClassVar[str] = "ror"
    radius: float = 0.1
    n: int = 3

    def neighbourhood(self, cloud: PointCloud) -> tuple[int, Radius, npt.NDArray[np.bool_]]:
        """Every point, one radius."""
        return self.n, self.radius, cloud.everything()


@dataclass(frozen=True, slots=True)
class Dror(_Sparse):
    """Dynamic radius outlier removal: fewer than ``n`` neighbours within ``max(r_min, beta * r * alpha)``."""

    name: ClassVar[str] = "dror"
    beta: float = 3.0
    r_min: float = 0.04
    n: int = 3
    alpha: float = ANGULAR_RESOLUTION_RAD

    def neighbourhood(self, cloud: PointCloud) -> tuple[int, Radius, npt.NDArray[np.bool_]]:
        """Every point, a radius growing with its range."""
        return self.n, _dynamic_radius(cloud, self.r_min, self.beta, self.alpha), cloud.everything()


@dataclass(frozen=True, slots=True)
class Lior(_Sparse):
    """Low-intensity outlier removal: intensity below ``mu`` and fewer than ``n`` neighbours within ``radius``."""

    name: ClassVar[str] = "lior"
    mu: float = 100.0
    radius: float = 0.1
    n: int = 3

    def neighbourhood(self, cloud: PointCloud) -> tuple[int, Radius, npt.NDArray[np.bool_]]:
        """The points of low intensity, one radius."""
        return self.n, self.radius, cloud.intensity < self.mu


@dataclass(frozen=True, slots=True)
class Lidror(_Sparse):
    """LIDROR: intensity below ``mu`` and fewer than ``n`` neighbours within ``max(r_min, phi * r * alpha)``."""

    name: ClassVar[str] = "lidror"
    mu: float = 90.0
    r_min: float = 0.001
    phi: float = 0.01
    n: int = 4
    alpha: float = ANGULAR_RESOLUTION_RAD

    def neighbourhood(self, cloud: PointCloud) -> tuple[int, Radius, npt.NDArray[np.bool_]]:
        """The points of low intensity, a radius growing with their range."""
        return self.n, _dynamic_radius(cloud, self.r_min, self.phi, self.alpha), cloud.intensity < self.mu


@dataclass(frozen=True, slots=True)
class Sor(DustFilter):
    """Statistical outlier removal over the mean distance to the ``k`` nearest points."""

    name: ClassVar[str] = "sor"
    k: int = 8
    std_ratio: float = 1.0

    def _k(self, cloud: PointCloud) -> int:
        return min(self.k, cloud.n_points - 1)

    def query(self, cloud: PointCloud) -> NeighbourQuery | None:
        """The k+1 nearest points of every point, unbounded."""
        return NeighbourQuery(self._k(cloud) + 1, np.inf, cloud.everything()) if self._k(cloud) > 0 else None

    def dust(self, cloud: PointCloud) -> npt.NDArray[np.bool_]:
        """Points whose mean distance to their k nearest is above the frame's mean + std_ratio std."""
        k = self._k(cloud)
        if k <= 0:
            return np.zeros(cloud.n_points, dtype=bool)
        mean_distance = cloud.neighbour_distances(k, np.inf, cloud.everything()).mean(axis=1)
        limit = mean_distance.mean() + self.std_ratio * mean_distance.std()
        result: npt.NDArray[np.bool_] = mean_distance > limit
        return result


@dataclass(frozen=True, slots=True)
class Prelabel(DustFilter):
    """The build's pre-labels: dust where the pre-labeler's score is above 0.5."""

    name: ClassVar[str] = "prelabel"

    def dust(self, cloud: PointCloud) -> npt.NDArray[np.bool_]:
        """Points the pre-labeler scored above 0.5."""
        if cloud.prelabel_score is None:
            raise ValueError("the frame has no prelabel_score column")
        result: npt.NDArray[np.bool_] = cloud.prelabel_score > PRELABEL_THRESHOLD
        return result


#: The methods by their command-line names.
METHODS: dict[str, type[DustFilter]] = {method.name: method for method in (Ror, Sor, Dror, Lior, Lidror, Prelabel)}


def method_params(method: type[DustFilter]) -> dict[str, Any]:
    """A method's parameter names and default values, in declaration order."""
    return {item.name: item.default for item in fields(method)}


def reserve_for(cloud: PointCloud, filters: Iterable[DustFilter]) -> None:
    """Make the one neighbour query that answers every filter's (a grid's candidates)."""
    merged: NeighbourQuery | None = None
    for candidate in filters:
        query = candidate.query(cloud)
        if query is not None:
            merged = query if merged is None else merged.union(query)
    if merged is not None:
        cloud.reserve(merged)
