"""The calibration file of a run: the extrinsic with its score and per-axis uncertainty, and what a
reader needs to judge it (mode, per-frame scores, search box, axes at its bound, observability,
poorly observed axes, the edge points of each kind, the coarse stage, timings, the configuration
and the inputs)."""

from __future__ import annotations

from typing import Any

import numpy as np

from fusionloc.calib.camera import CameraModel
from fusionloc.calib.formats import Calibration, default_provenance
from fusionloc.calib.pipeline import CalibConfig, CalibrationRun


def calibration_from_run(result: CalibrationRun, config: CalibConfig, camera: CameraModel, inputs: list[str],
                         *, targetless: bool, motion: str = "", tool: str = "calib-lidar-cam") -> Calibration:
    """The :class:`Calibration` to write for ``result`` (from ``inputs``, with ``config``); ``motion``
    says whether the scans were moved to their images' times (the recording's note)."""
    unc = result.fine.uncertainty
    extra: dict[str, Any] = {
        "mode": "targetless" if targetless else "target",
        "frame_scores": result.frame_scores(),
        "start_score": float(result.fine.start_score),
        "uncertainty_method": "1 sigma (deg, cm; camera frame): cluster-robust sandwich + score profile"
        + (f", or {config.fine.bootstrap} frame resamples if larger" if config.fine.bootstrap else ""),
        "poorly_observed_axes": result.poorly_observed,
        "search_box": {"half_width_deg": result.fine.search_box[0], "half_width_cm": result.fine.search_box[1],
                       "around": "initial calibration" if targetless else "coarse stage"},
        "axes_at_search_bound": list(result.fine.at_bound),
        "scan_motion": motion or "not recorded",
        "edge_points": dict(result.edge_points),
        "timings_s": {k: round(float(v), 3) for k, v in result.timings_s.items()},
        "config": config.to_dict(),
    }
    if result.observability is not None:
        obs = result.observability
        extra["observability"] = {"usable_frames": obs.usable_frames, "edge_points_in_view": obs.points_in_view,
                                  "inverse_depth_spread": round(obs.inverse_depth_spread, 4),
                                  "edge_direction_ratio": round(obs.edge_direction_ratio, 4),
                                  "bearing_spread": round(obs.bearing_spread, 4), "warnings": list(obs.warnings)}
    if result.coarse is not None:
        extra["coarse"] = {"T_cam_lidar": [[float(v) for v in row] for row in result.coarse.T_cam_lidar],
                           "poses_used": result.coarse.used,
                           "reprojection_rms_px": float(result.coarse.reprojection_rms_px),
                           "kabsch_rms_m": float(result.coarse.kabsch_rms_m)}
    if result.rejected:
        extra["rejected_poses"] = dict(result.rejected)
    provenance = default_provenance(inputs)
    provenance["tool"] = tool
    return Calibration(np.asarray(result.T_cam_lidar), camera, float(result.fine.score),
                       {k: (None if not np.isfinite(v) else round(float(v), 4)) for k, v in unc.items()},
                       provenance, extra)
