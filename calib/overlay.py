"""Overlay PNGs of a calibration run: LiDAR points coloured by range over the image for the
initial, coarse and final extrinsic, and the edge-alignment view (the image's inverse distance
transform with the LiDAR edge points at the final extrinsic, in target mode the board's outline
in place of its own ring edges); the final ones carry the per-axis
1-sigma uncertainty and name the poorly observed axes and those on the search bound."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray

from fusionloc.atomic import atomic_dir
from fusionloc.calib.camera import CameraModel
from fusionloc.calib.edges import edge_distance_image
from fusionloc.calib.frames import Recording
from fusionloc.calib.pipeline import CalibConfig, CalibrationRun, scan_edge_points, with_board_outline
from fusionloc.calib.projection import project_points
from fusionloc.calib.transforms import transform_points
from fusionloc.errors import InputError

MAX_RANGE_M = 30.0


def _draw_points(canvas_bgr: NDArray[np.uint8], points_lidar: NDArray[np.float64], values: NDArray[np.float64],
                 T_cam_lidar: NDArray[np.float64], camera: CameraModel, vmax: float) -> NDArray[np.uint8]:
    proj = project_points(transform_points(T_cam_lidar, points_lidar), camera)
    keep = np.flatnonzero(proj.in_image)
    level = np.clip(values[keep] / vmax * 255.0, 0, 255).astype(np.uint8)
    colours = cv2.applyColorMap(level.reshape(-1, 1), cv2.COLORMAP_JET).reshape(-1, 3)
    out = canvas_bgr.copy()
    cols = np.floor(proj.uv[keep, 0] + 0.5).astype(int)
    rows = np.floor(proj.uv[keep, 1] + 0.5).astype(int)
    for (c, r), colour in zip(zip(cols, rows, strict=True), colours, strict=True):
        cv2.circle(out, (int(c), int(r)), 1, tuple(int(v) for v in colour), -1)
    return out


def _png(image_bgr: NDArray[np.uint8], path: Path) -> None:
    ok, data = cv2.imencode(".png", image_bgr)
    if not ok:
        raise InputError(f"{path}: PNG encoding failed")
    path.write_bytes(data.tobytes())


def uncertainty_lines(run: CalibrationRun) -> list[str]:
    """The report printed on the final overlays: 1-sigma per axis, poorly observed and bound axes."""
    unc = run.fine.uncertainty
    lines = ["1 sigma: " + "  ".join(f"{k} {v:.3g}" for k, v in unc.items())]
    if run.poorly_observed:
        lines.append("POORLY OBSERVED: " + ", ".join(run.poorly_observed))
    if run.fine.at_bound:
        lines.append("ON THE SEARCH BOUND: " + ", ".join(run.fine.at_bound))
    return lines


def _caption(image_bgr: NDArray[np.uint8], lines: list[str]) -> NDArray[np.uint8]:
    out = image_bgr.copy()
    scale = max(0.35, image_bgr.shape[1] / 2400)
    step = int(24 * scale / 0.5)
    width = max(cv2.getTextSize(line, cv2.FONT_HERSHEY_SIMPLEX, scale, 1)[0][0] for line in lines)
    cv2.rectangle(out, (0, 0), (width + 16, step * len(lines) + step // 2), (0, 0, 0), -1)
    for k, line in enumerate(lines):
        colour = (255, 255, 255) if k == 0 else (80, 80, 255)
        cv2.putText(out, line, (8, step * (k + 1)), cv2.FONT_HERSHEY_SIMPLEX, scale, colour, 1, cv2.LINE_AA)
    return out


def write_overlays(out_dir: Path, recording: Recording, run: CalibrationRun, config: CalibConfig, *,
                   overwrite: bool = False, max_views: int = 6) -> list[Path]:
    """Write the overlay PNGs of up to ``max_views`` frames into ``out_dir`` (atomically, as one folder)."""
    stages = [("initial", run.T_initial), ("coarse", None if run.coarse is None else run.coarse.T_cam_lidar),
              ("final", run.T_cam_lidar)]
    written = []
    report = uncertainty_lines(run)
    with atomic_dir(out_dir, overwrite=overwrite) as tmp:
        for k, view in enumerate(run.views[:max_views]):
            image_bgr = np.asarray(cv2.cvtColor(recording.images[view.image].image_rgb, cv2.COLOR_RGB2BGR), np.uint8)
            scan = recording.scans[view.scans[0]]
            ranges = np.linalg.norm(scan.points_lidar, axis=1)
            for stage, T in stages:
                if T is None:
                    continue
                name = f"frame{k:02d}_{stage}.png"
                drawn = _draw_points(image_bgr, scan.points_lidar, ranges, T, recording.camera, MAX_RANGE_M)
                _png(_caption(drawn, report) if stage == "final" else drawn, tmp / name)
                written.append(out_dir / name)
            D = edge_distance_image(recording.images[view.image].image_rgb, config.edge_alpha, config.edge_gamma)
            heat = cv2.applyColorMap((np.clip(D / max(float(D.max()), 1e-9), 0, 1) * 255).astype(np.uint8),
                                     cv2.COLORMAP_BONE)
            points, weights, _ = scan_edge_points(scan, config)
            if view.T_lidar_board is not None:  # what the fine stage scored: the board's outline
                points, weights = with_board_outline(points, weights, view.T_lidar_board, config)
            name = f"frame{k:02d}_edges_final.png"
            _png(_caption(_draw_points(heat, points, weights, run.T_cam_lidar, recording.camera,
                                       float(weights.max(initial=1.0))), report), tmp / name)
            written.append(out_dir / name)
    return written
