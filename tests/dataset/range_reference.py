"""Brute-force range rendering, the independent reference for the range-channel tests."""

from __future__ import annotations

import numpy as np


def brute_force_mm(points_lidar, T_cam_lidar, camera, size_wh, mode="euclidean"):
    """Per point: project, full-resolution pixel, stored pixel; keep the smallest range (a loop)."""
    P = (T_cam_lidar[:3, :3] @ points_lidar.T).T + T_cam_lidar[:3, 3]
    uv = camera.project(P)
    w_out, h_out = size_wh
    best: dict[tuple[int, int], float] = {}
    for p, (u, v) in zip(P, uv, strict=True):
        if p[2] <= 0.05 or not np.isfinite(u):
            continue
        col, row = int(np.floor(u + 0.5)), int(np.floor(v + 0.5))
        if not (0 <= col < camera.width and 0 <= row < camera.height):
            continue
        key = (int(np.floor((row + 0.5) * h_out / camera.height)), int(np.floor((col + 0.5) * w_out / camera.width)))
        r = float(np.linalg.norm(p)) if mode == "euclidean" else float(p[2])
        if not 1 <= round(r * 1000) <= 65535:  # beyond uint16 millimetres: no return
            continue
        best[key] = min(best.get(key, np.inf), r)
    out = np.zeros((h_out, w_out), np.int64)
    for (r, c), value in best.items():
        out[r, c] = round(value * 1000)
    return out
