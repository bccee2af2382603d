"""Scan-to-map measurement model of the particle filter: a likelihood field (Thrun et al.,
Probabilistic Robotics, 6.4) over a precomputed, truncated distance grid of the map.

- :class:`DistanceField`: the Euclidean distance (m) from every cell centre of a grid over the map to
  the nearest map point, up to ``max_m``, as uint8 steps of ``max_m / 255``; a fine field (``cell_m``,
  up to the truncation τ) weighs the particles, a coarse one (``init_cell_m``, up to the wider
  ``init_truncation_m``) the candidates drawn around a CNN pose.
- :class:`MapModel`: per frame, the scan (camera frame) is motion-compensated with the filter's
  velocity, voxel-subsampled and cut to ``scan_points`` points; particle i then gets

      log p(z | xᵢ) = -Σⱼ min(d(Rᵢ pⱼ + tᵢ), τ)² / (2 σ²) · (n_eff / M)

  with d the distance field, τ the truncation (points on things that moved or fell cost at most
  τ² / 2σ²) and n_eff ≤ M the number of points counted as independent (temperature of the field).

The particle loop is compiled (numba): it is many times faster than querying a KD-tree of the map
for every transformed point (``bench/bench_map.py`` measures both).
"""

from __future__ import annotations

import math
import os
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
from numba import njit
from numpy.typing import NDArray

from fusionloc.dataset.poses import PoseTrack
from fusionloc.errors import FilterError

Array = NDArray[np.float64]
MAX_CELLS = 1_000_000_000


@dataclass(frozen=True)
class MapConfig:
    """Settings of the map measurement model and of the map-mode filter.

    ``position_noise_m`` replaces the filter's position random walk when a map is used (the CNN-matched
    walk of ``--sigma-from`` suits CNN-only filtering). ``seed_position_std_m`` is the spread (m, per
    world axis) of the particles drawn around a CNN pose at the start and when the filter is lost;
    None: the filter's ``init_position_m`` on every axis; ``seed_velocity_m_s`` that of their velocities
    (per axis; 2 m/s chosen on the val drive: 5 m/s let one of two filter seeds settle on a wrong mode).
    ``lost_fraction``: a frame is lost when
    fewer of the scan's points than this lie within ``inlier_m`` of the map at the estimate; after
    ``lost_frames`` lost frames in a row the particles are drawn again around the CNN (and the route).
    For ``coarse_frames`` frames after such a draw the particles are weighed with the coarse field, whose
    wider truncation holds them while their velocities (unknown at a draw) settle.
    ``route_fraction`` of the candidates of a draw lie along the map's route instead (a route pose,
    ``route_spread_m`` per horizontal axis and a tenth of it vertically, with the route's orientation
    turned by ``route_spread_deg`` per axis and its velocity), when the map has one: however far off
    the CNN is, some candidates lie where the robot is.
    ``far_frames``: after this many frames in a row whose CNN pose lies beyond the gate of every
    particle the scan is tried around the CNN pose, and the particles are drawn again when it fits
    there by more than ``far_margin`` (log-likelihood, coarse field) better (a look-alike place).
    An accepted ICP refinement of the estimate moves the particles onto it, and ``icp_velocity_gain``
    of its correction per second of the frame's step is added to their velocities
    (``ParticleFilter.correct``): at a few frames per second a velocity error of 1 m/s is decimetres
    per frame, more than the scan's likelihood field alone holds along a street of long facades.
    """

    cell_m: float = 0.1
    init_cell_m: float = 0.3
    scan_voxel_m: float = 0.5
    scan_points: int = 300
    sigma_m: float = 0.15
    truncation_m: float = 0.5
    effective_points: float = 5.0
    init_candidates: int = 20
    init_truncation_m: float = 1.5
    position_noise_m: float = 0.2
    seed_position_std_m: tuple[float, float, float] | None = None
    seed_velocity_m_s: float = 2.0
    inlier_m: float = 0.3
    coarse_frames: int = 3
    lost_fraction: float = 0.7
    lost_frames: int = 2
    route_fraction: float = 0.5
    route_spread_m: float = 1.0
    route_spread_deg: float = 2.0
    far_frames: int = 10
    far_margin: float = 20.0
    icp_velocity_gain: float = 0.5

    def __post_init__(self) -> None:
        for name in ("cell_m", "init_cell_m", "scan_voxel_m", "sigma_m", "truncation_m", "effective_points",
                     "seed_velocity_m_s", "far_margin",
                     "init_truncation_m", "inlier_m"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise FilterError(f"map {name}: expected a finite value > 0, got {value}")
        if self.scan_points < 10:
            raise FilterError(f"map scan_points: expected >= 10, got {self.scan_points}")
        if self.coarse_frames < 0:
            raise FilterError(f"map coarse_frames: expected >= 0, got {self.coarse_frames}")
        if self.far_frames < 1:
            raise FilterError(f"map far_frames: expected >= 1, got {self.far_frames}")
        if self.init_candidates < 1:
            raise FilterError(f"map init_candidates: expected >= 1, got {self.init_candidates}")
        if not (math.isfinite(self.position_noise_m) and self.position_noise_m >= 0):
            raise FilterError(f"map position_noise_m: expected a finite value >= 0, got {self.position_noise_m}")
        if self.seed_position_std_m is not None:
            std = np.asarray(self.seed_position_std_m, dtype=np.float64)
            if std.shape != (3,) or not np.all(np.isfinite(std) & (std >= 0)):
                raise FilterError(f"map seed_position_std_m: expected 3 finite values >= 0, "
                                  f"got {self.seed_position_std_m}")
        if self.inlier_m > self.truncation_m:
            raise FilterError(f"map inlier_m: at most truncation_m ({self.truncation_m} m), got {self.inlier_m}")
        if self.lost_frames < 1:
            raise FilterError(f"map lost_frames: expected >= 1, got {self.lost_frames}")
        if not 0 < self.lost_fraction < 1:
            raise FilterError(f"map lost_fraction: expected in (0, 1), got {self.lost_fraction}")
        if not 0 <= self.route_fraction < 1:
            raise FilterError(f"map route_fraction: expected in [0, 1), got {self.route_fraction}")
        for name in ("route_spread_m", "route_spread_deg", "icp_velocity_gain"):
            if not (math.isfinite(getattr(self, name)) and getattr(self, name) >= 0):
                raise FilterError(f"map {name}: expected a finite value >= 0, got {getattr(self, name)}")

    def to_dict(self) -> dict[str, object]:
        data = asdict(self)
        if self.seed_position_std_m is not None:
            data["seed_position_std_m"] = [float(v) for v in self.seed_position_std_m]
        return data

    @classmethod
    def from_dict(cls, data: dict[str, object]) -> MapConfig:
        unknown = sorted(set(data) - set(cls.__dataclass_fields__))
        if unknown:
            raise FilterError(f"map config: unknown fields {unknown}")
        values = dict(data)
        if values.get("seed_position_std_m") is not None:
            values["seed_position_std_m"] = tuple(float(v) for v in values["seed_position_std_m"])  # type: ignore[attr-defined]
        return cls(**values)  # type: ignore[arg-type]


@njit(cache=True)
def _splat(points: Array, origin: Array, cell_m: float, reach: int, scale: float, grid: NDArray[np.uint8]) -> None:
    """grid[c] = min over points p within ``reach`` cells of rint(‖centre(c) - p‖ / scale), capped at 255."""
    nx, ny, nz = grid.shape
    limit = (reach * cell_m) ** 2
    for k in range(points.shape[0]):
        fx, fy, fz = (points[k, 0] - origin[0]) / cell_m, (points[k, 1] - origin[1]) / cell_m, \
            (points[k, 2] - origin[2]) / cell_m
        cx, cy, cz = int(math.floor(fx)), int(math.floor(fy)), int(math.floor(fz))
        for ix in range(max(cx - reach, 0), min(cx + reach + 1, nx)):
            ddx = (ix + 0.5 - fx) * cell_m
            for iy in range(max(cy - reach, 0), min(cy + reach + 1, ny)):
                ddy = (iy + 0.5 - fy) * cell_m
                dxy = ddx * ddx + ddy * ddy
                if dxy > limit:
                    continue
                for iz in range(max(cz - reach, 0), min(cz + reach + 1, nz)):
                    ddz = (iz + 0.5 - fz) * cell_m
                    d2 = dxy + ddz * ddz
                    if d2 <= limit:
                        q = min(int(math.sqrt(d2) / scale + 0.5), 255)
                        if q < grid[ix, iy, iz]:
                            grid[ix, iy, iz] = q


class DistanceField:
    """Truncated distance (m) from each cell centre of a grid to the nearest map point: ``origin`` (3,)
    of cell (0,0,0)'s corner, cells of ``cell_m``, uint8 steps of ``max_m / 255`` (255: ``max_m`` or farther).

    Built by splatting every map point into the cells within ``max_m`` of it (compiled): exact
    point-to-centre distances, and far cheaper than a full distance transform of the grid when only
    distances up to the truncation matter.
    """

    def __init__(self, points_world: Array, cell_m: float = 0.1, max_m: float = 0.5) -> None:
        pts = np.ascontiguousarray(points_world, dtype=np.float64)
        if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) == 0:
            raise FilterError(f"map points: expected (N,3) with N > 0, got {pts.shape}")
        margin = max_m + cell_m
        self.origin = pts.min(axis=0) - margin
        self.cell_m = float(cell_m)
        self.max_m = float(max_m)
        self.scale = self.max_m / 255.0
        shape = np.ceil((pts.max(axis=0) + margin - self.origin) / cell_m).astype(np.int64) + 1
        if int(np.prod(shape)) > MAX_CELLS:
            raise FilterError(f"map extent {np.round(shape * cell_m, 1).tolist()} m: the distance grid at "
                              f"{cell_m} m would exceed {MAX_CELLS:.0e} cells; use a larger cell")
        self.shape = tuple(int(s) for s in shape)
        self.grid = np.full(self.shape, 255, dtype=np.uint8)
        pts = pts[np.argsort(voxel_keys(pts - self.origin, cell_m))]  # grid order: neighbours stay in cache
        _splat(pts, self.origin, self.cell_m, int(math.ceil(max_m / cell_m)), self.scale, self.grid)

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> DistanceField:
        """A field saved by :meth:`save`."""
        field = cls.__new__(cls)
        with np.load(path) as data:
            field.origin, field.grid = data["origin"], data["grid"]
            field.cell_m, field.max_m = float(data["cell_m"]), float(data["max_m"])
        field.scale = field.max_m / 255.0
        field.shape = tuple(int(v) for v in field.grid.shape)
        return field

    def save(self, path: str | os.PathLike[str]) -> None:
        """Compressed ``.npz`` (the grid is mostly 255: about 1/30 of its size)."""
        np.savez_compressed(path, origin=self.origin, grid=self.grid, cell_m=self.cell_m, max_m=self.max_m)

    def distances(self, points_world: Array) -> tuple[Array, NDArray[np.bool_]]:
        """Distances (K,) of world points (K,3) to the map, ``max_m`` outside the grid, and inside (K,)."""
        idx = np.floor((np.asarray(points_world) - self.origin) / self.cell_m).astype(np.int64)
        inside = np.all((idx >= 0) & (idx < np.array(self.shape)), axis=1)
        d = np.full(len(idx), self.max_m)
        i = idx[inside]
        d[inside] = self.grid[i[:, 0], i[:, 1], i[:, 2]] * self.scale
        return d, inside


@njit(cache=True, fastmath=True)
def _field_sums(grid: NDArray[np.uint8], origin: Array, inv_cell: float, scale: float, max_m: float,
                pos: Array, quat: Array, pts: Array, trunc: float) -> tuple[Array, NDArray[np.int64]]:
    """Per particle (columns of pos (3,N), quat (4,N) x y z w): Σⱼ min(d, τ)² over pts (M,3) and how
    many transformed points fall inside the grid. Point-major: one point's N transforms land in a few
    nearby cells, so the grid stays in cache."""
    n, m = pos.shape[1], pts.shape[0]
    nx, ny, nz = grid.shape
    R = np.empty((n, 12))
    for i in range(n):
        x, y, z, w = quat[0, i], quat[1, i], quat[2, i], quat[3, i]
        R[i, 0], R[i, 1], R[i, 2] = 1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)
        R[i, 3], R[i, 4], R[i, 5] = 2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)
        R[i, 6], R[i, 7], R[i, 8] = 2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)
        R[i, 9], R[i, 10], R[i, 11] = pos[0, i] - origin[0], pos[1, i] - origin[1], pos[2, i] - origin[2]
    sums = np.zeros(n)
    inside = np.zeros(n, dtype=np.int64)
    t2 = trunc * trunc
    for j in range(m):
        px, py, pz = pts[j, 0], pts[j, 1], pts[j, 2]
        for i in range(n):
            fx = (R[i, 0] * px + R[i, 1] * py + R[i, 2] * pz + R[i, 9]) * inv_cell
            fy = (R[i, 3] * px + R[i, 4] * py + R[i, 5] * pz + R[i, 10]) * inv_cell
            fz = (R[i, 6] * px + R[i, 7] * py + R[i, 8] * pz + R[i, 11]) * inv_cell
            if 0.0 <= fx < nx and 0.0 <= fy < ny and 0.0 <= fz < nz:  # int() is floor here
                d = grid[int(fx), int(fy), int(fz)] * scale
                inside[i] += 1
            else:
                d = max_m
            sums[i] += min(d * d, t2)
    return sums, inside


def deskew_camera_points(points_cam: Array, dt_s: Array | None, velocity_world: Array,
                         angular_world: Array, R_world_cam: Array) -> Array:
    """Points (M,3) measured ``dt_s`` (M,) after the frame's stamp, moved into the camera frame at the
    stamp with constant velocity (first order): p' = p + (ω_c × p + v_c) dt, v_c = Rᵀ v, ω_c = Rᵀ ω."""
    if dt_s is None:
        return points_cam
    v_c, w_c = R_world_cam.T @ velocity_world, R_world_cam.T @ angular_world
    return points_cam + (np.cross(w_c, points_cam) + v_c) * dt_s[:, None]


def voxel_keys(points: Array, voxel_m: float) -> NDArray[np.int64]:
    """One int64 key per point (M,3) from its voxel index (21 bits per axis, wrapping beyond ±105 km at 0.1 m)."""
    idx = np.floor(points / voxel_m).astype(np.int64) & ((1 << 21) - 1)
    return (idx[:, 0] << 42) | (idx[:, 1] << 21) | idx[:, 2]


def voxel_subsample(points: Array, voxel_m: float, count: int, rng: np.random.Generator) -> NDArray[np.intp]:
    """Indices of one point per occupied voxel of ``voxel_m``, then at most ``count`` of them at random."""
    keys = voxel_keys(points, voxel_m)
    order = np.argsort(keys)
    ordered = keys[order]
    first = order[np.concatenate(([True], ordered[1:] != ordered[:-1]))]  # one point of each voxel
    if len(first) > count:
        first = rng.choice(first, count, replace=False)
    return np.sort(first)


class MapModel:
    """The likelihood field of a map (points (N,3) in the world frame) with its settings."""

    def __init__(self, points_world: Array, config: MapConfig | None = None,
                 cache_dir: str | os.PathLike[str] | None = None, route: PoseTrack | None = None) -> None:
        """``cache_dir``: where the two fields are kept as ``field_<cell>_<max>.npz`` (``build-map``
        writes those of the default settings beside the map); a field not there is computed.
        ``route``: the camera poses the map was recorded from (``T_world_cam``), or None."""
        self.config = config or MapConfig()
        c = self.config
        pts = np.asarray(points_world, dtype=np.float64)
        # the route's positions (K,3), quaternions (K,4) x y z w and velocities (K,3) m/s
        self.route: tuple[Array, Array, Array] | None = None
        if route is not None:
            from scipy.spatial.transform import Rotation

            xyz = route.T_parent_child[:, :3, 3].copy()
            t_s = (route.stamps_ns - route.stamps_ns[0]) * 1e-9
            velocity = np.gradient(xyz, t_s, axis=0) if len(xyz) > 1 else np.zeros_like(xyz)
            self.route = xyz, Rotation.from_matrix(route.T_parent_child[:, :3, :3]).as_quat(), velocity
        self.field = self._field(pts, c.cell_m, c.truncation_m, cache_dir)
        self.coarse_field = self._field(pts, c.init_cell_m, c.init_truncation_m, cache_dir)

    @staticmethod
    def field_name(cell_m: float, max_m: float) -> str:
        return f"field_{cell_m:g}_{max_m:g}.npz"

    @classmethod
    def _field(cls, pts: Array, cell_m: float, max_m: float, cache_dir: str | os.PathLike[str] | None
               ) -> DistanceField:
        path = None if cache_dir is None else Path(cache_dir) / cls.field_name(cell_m, max_m)
        if path is not None and path.is_file():
            return DistanceField.load(path)
        # the map's points at the field's cell size: as exact at that resolution, and fewer to splat
        return DistanceField(pts[np.unique(voxel_keys(pts, cell_m), return_index=True)[1]], cell_m, max_m)

    def save_fields(self, cache_dir: str | os.PathLike[str]) -> None:
        for f in (self.field, self.coarse_field):
            f.save(Path(cache_dir) / self.field_name(f.cell_m, f.max_m))

    def log_likelihood(self, position: Array, quat_xyzw: Array, points_cam: Array,
                       coarse: bool = False) -> tuple[Array, NDArray[np.int64]]:
        """log p(z | xᵢ) (N,) of the module docstring for particles position (3,N), quat (4,N) x y z w
        and scan points (M,3) in the camera frame; and how many points fall inside the grid (N,).
        ``coarse``: the wide field (truncation ``init_truncation_m``)."""
        c = self.config
        f = self.coarse_field if coarse else self.field
        sums, inside = _field_sums(f.grid, f.origin, 1.0 / f.cell_m, f.scale, f.max_m,
                                   np.ascontiguousarray(position), np.ascontiguousarray(quat_xyzw),
                                   np.ascontiguousarray(points_cam), f.max_m)
        weight = min(c.effective_points, len(points_cam)) / max(len(points_cam), 1)
        return -sums * (weight / (2.0 * c.sigma_m**2)), inside

    def inlier_fraction(self, T_world_cam: Array, points_cam: Array) -> float:
        """Fraction of the points (M,3) within ``inlier_m`` of the map at the pose (4,4)."""
        d, _ = self.field.distances(points_cam @ T_world_cam[:3, :3].T + T_world_cam[:3, 3])
        return float(np.mean(d <= self.config.inlier_m)) if len(d) else 0.0
