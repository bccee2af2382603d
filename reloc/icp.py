"""ICP refinement of the filter's estimate against the map (point-to-plane), with gates.

The scan (camera frame, motion-compensated) is voxel-downsampled (at most ``max_points``) and registered to the map (one
point per ``map_voxel_m`` voxel, with its normal) by Gauss-Newton on the point-to-plane error
Σ ((T pᵢ - qᵢ) · nᵢ)² over the correspondences (nearest map point) closer than
``max_correspondence_m`` (Chen & Medioni 1992; the linearisation of Low 2004: δ = [ω, v],
rᵢ + (pᵢ × nᵢ) · ω + nᵢ · v). It is Open3D's ``registration_icp`` with
``TransformationEstimationPointToPlane``, but over a SciPy KD-tree of the whole map built once:
Open3D rebuilds the target's KD-tree on every call, which alone takes longer than the frame
(``bench/bench_map.py`` times both). The iterations run on ``coarse_points`` of the scan
points until they converge, then ``fine_iterations`` more on all ``max_points``: the
correspondences are what costs, and most iterations need only a few hundred. The result is
accepted when its fitness (fraction of scan points with a correspondence) is at least
``min_fitness``, the RMSE of its point-to-plane residuals at most ``max_rmse_m``, and it moves the
estimate by at most ``max_correction_m`` / ``max_correction_deg``; otherwise the filter's pose is
kept (the fallback).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from fusionloc.calib.transforms import from_rotvec, transform_error
from fusionloc.errors import FilterError
from fusionloc.reloc.map_likelihood import voxel_keys, voxel_subsample

Array = NDArray[np.float64]


@dataclass(frozen=True)
class IcpConfig:
    """ICP settings and gates."""

    voxel_m: float = 0.5
    max_points: int = 1500
    coarse_points: int = 500
    fine_iterations: int = 2
    map_voxel_m: float = 0.2
    max_correspondence_m: float = 0.5
    iterations: int = 10
    min_fitness: float = 0.6
    max_rmse_m: float = 0.12
    max_correction_m: float = 1.5
    max_correction_deg: float = 5.0

    def __post_init__(self) -> None:
        for name in ("voxel_m", "map_voxel_m", "max_correspondence_m", "max_rmse_m", "max_correction_m",
                     "max_correction_deg"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise FilterError(f"icp {name}: expected a finite value > 0, got {value}")
        if not 10 <= self.coarse_points <= self.max_points:
            raise FilterError(f"icp points: expected 10 <= coarse_points <= max_points, got {self.coarse_points} "
                              f"and {self.max_points}")
        if not 1 <= self.fine_iterations <= self.iterations:
            raise FilterError(f"icp iterations: expected 1 <= fine_iterations <= iterations, got "
                              f"{self.fine_iterations} and {self.iterations}")
        if not 0 < self.min_fitness <= 1:
            raise FilterError(f"icp min_fitness: expected in (0, 1], got {self.min_fitness}")

    def to_dict(self) -> dict[str, object]:
        return asdict(self)


@dataclass(frozen=True)
class IcpResult:
    """The refined pose (the input pose when rejected), whether the gates passed, and ICP's figures."""

    T_world_cam: Array
    accepted: bool
    fitness: float
    rmse_m: float
    reason: str = ""


class PlaneTarget:
    """What point-to-plane ICP registers to: points (N,3) with unit normals (N,3) and their KD-tree."""

    def __init__(self, points: Array, normals: Array) -> None:
        self.points, self.normals = points, normals
        self.tree = cKDTree(points)


def point_to_plane(source: Array, target: PlaneTarget, T: Array, iterations: int,
                   max_correspondence_m: float) -> tuple[Array, float, float]:
    """Gauss-Newton on Σ ((T pᵢ - qᵢ) · nᵢ)² from ``T`` (4,4) for the source points (M,3), each
    matched to its nearest target point within ``max_correspondence_m``; stops after ``iterations``
    or once a step is under 1e-4 rad and 1 mm. Returns (T, fitness, rmse) with the fitness (share of
    source points matched) and the point-to-plane RMSE of the last step's correspondences; the RMSE
    is NaN (and T the last pose reached) when fewer than 6 points were matched. Deterministic: the
    same input gives the same bits, which Open3D's parallel reductions do not."""
    fitness, rmse = 0.0, float("nan")
    for _ in range(iterations):
        world = source @ T[:3, :3].T + T[:3, 3]
        dist, idx = target.tree.query(world, distance_upper_bound=max_correspondence_m)
        ok = np.isfinite(dist)
        fitness = float(ok.mean())
        if ok.sum() < 6:
            return T, fitness, float("nan")
        p, q, n = world[ok], target.points[idx[ok]], target.normals[idx[ok]]
        r = np.einsum("ij,ij->i", p - q, n)
        rmse = float(np.sqrt(np.mean(r**2)))
        J = np.hstack([np.cross(p, n), n])  # d r / d [ω, v] of the left perturbation
        delta = np.linalg.lstsq(J, -r, rcond=None)[0]
        T = from_rotvec(delta[:3], delta[3:]) @ T
        if np.linalg.norm(delta[:3]) < 1e-4 and np.linalg.norm(delta[3:]) < 1e-3:  # 0.006 deg, 1 mm
            break
    return T, fitness, rmse


class IcpRefiner:
    """Point-to-plane ICP of scans against a map (points (N,3), normals (N,3), world frame)."""

    def __init__(self, points_world: Array, normals_world: Array, config: IcpConfig | None = None) -> None:
        pts = np.asarray(points_world, dtype=np.float64)
        nrm = np.asarray(normals_world, dtype=np.float64)
        if pts.ndim != 2 or pts.shape[1] != 3 or nrm.shape != pts.shape or not len(pts):
            raise FilterError(f"icp map: expected points and normals (N,3) with N > 0, got {pts.shape} and "
                              f"{nrm.shape}")
        self.config = config or IcpConfig()
        keep = np.unique(voxel_keys(pts, self.config.map_voxel_m), return_index=True)[1]  # one point per voxel
        self.target = PlaneTarget(pts[keep], nrm[keep])

    @property
    def points(self) -> Array:
        return self.target.points

    @property
    def normals(self) -> Array:
        return self.target.normals

    def refine(self, T_world_cam: Array, points_cam: Array) -> IcpResult:
        """ICP from the pose (4,4) with the scan points (M,3) in the camera frame; gated (module docstring)."""
        c = self.config
        T0 = np.asarray(T_world_cam, dtype=np.float64)
        pts = np.asarray(points_cam, dtype=np.float64)
        src = pts[voxel_subsample(pts, c.voxel_m, c.max_points, np.random.default_rng(0))] if len(pts) else pts
        if len(src) < 10:
            return IcpResult(T0, False, 0.0, float("nan"), "too few scan points")
        coarse = src[np.random.default_rng(1).permutation(len(src))[:c.coarse_points]]
        T, fitness, rmse = T0, 0.0, float("nan")
        # iterate on a subset until it converges, then polish on all points (the gates see the last pass)
        for source, iterations in ((coarse, c.iterations - c.fine_iterations), (src, c.fine_iterations)):
            T, fitness, rmse = point_to_plane(source, self.target, T, iterations, c.max_correspondence_m)
            if iterations and not math.isfinite(rmse):
                return IcpResult(T0, False, fitness, rmse, "no correspondences")
        rot_deg, trans_m = transform_error(T, T0)
        if fitness < c.min_fitness:
            return IcpResult(T0, False, fitness, rmse, f"fitness {fitness:.2f} < {c.min_fitness}")
        if rmse > c.max_rmse_m:
            return IcpResult(T0, False, fitness, rmse, f"rmse {rmse:.3f} m > {c.max_rmse_m} m")
        if trans_m > c.max_correction_m or rot_deg > c.max_correction_deg:
            return IcpResult(T0, False, fitness, rmse, f"correction {trans_m:.2f} m / {rot_deg:.2f} deg too large")
        return IcpResult(T, True, fitness, rmse)


def open3d_refine(points_world: Array, normals_world: Array, T_world_cam: Array, points_cam: Array,
                  config: IcpConfig) -> tuple[Array, float, float]:
    """The same registration by Open3D (target: the map points given), for comparison: (T, fitness, rmse)."""
    import open3d as o3d

    target = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points_world))
    target.normals = o3d.utility.Vector3dVector(normals_world)
    pts = np.asarray(points_cam, dtype=np.float64)
    source = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(
        pts[voxel_subsample(pts, config.voxel_m, config.max_points, np.random.default_rng(0))]))  # as refine()
    result = o3d.pipelines.registration.registration_icp(
        source, target, config.max_correspondence_m, np.asarray(T_world_cam, dtype=np.float64),
        o3d.pipelines.registration.TransformationEstimationPointToPlane(),
        o3d.pipelines.registration.ICPConvergenceCriteria(max_iteration=config.iterations))
    return np.asarray(result.transformation), float(result.fitness), float(result.inlier_rmse)
