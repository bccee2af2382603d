"""TUM trajectory files: one pose per line, ``t tx ty tz qx qy qz qw`` (t in float seconds).

Inside fusionloc stamps are integer nanoseconds; seconds appear only in the file. Lines starting
with ``#`` are comments. evo and most SLAM tools read this format.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from fusionloc.atomic import write_text_atomic
from fusionloc.calib.transforms import poses_from_tq, tq_from_poses
from fusionloc.errors import FormatError


def stamps_ns_to_text(stamps_ns: NDArray[np.int64]) -> list[str]:
    """Exact decimal seconds (9 digits) of integer nanosecond stamps."""
    return [f"{int(s) // 1_000_000_000}.{int(s) % 1_000_000_000:09d}" for s in stamps_ns]


def _seconds_text_to_ns(text: str) -> int:
    """Parse decimal seconds into integer nanoseconds without float rounding."""
    sign = -1 if text.startswith("-") else 1
    whole, _, frac = text.lstrip("+-").partition(".")
    if "e" in text.lower():  # scientific notation: float is all we can do
        return int(round(float(text) * 1e9))
    frac = (frac + "000000000")[:9]
    return sign * (int(whole or "0") * 1_000_000_000 + int(frac))


QUATERNION_NORM_TOLERANCE = 1e-3


def read_tum(path: str | os.PathLike[str]) -> tuple[NDArray[np.int64], NDArray[np.float64]]:
    """Read a TUM file: (stamps_ns (N,), T_world_body (N,4,4)). Quaternions within
    QUATERNION_NORM_TOLERANCE of unit length (rounding in the text) are normalised; others are an error."""
    p = Path(path)
    try:
        lines = p.read_text(encoding="utf-8").splitlines()
    except OSError as err:
        raise FormatError(f"{p}: cannot read TUM file ({err.strerror})") from err
    except UnicodeDecodeError as err:
        raise FormatError(f"{p}: not a TUM text file (byte {err.start} is not UTF-8)") from err
    stamps: list[int] = []
    values: list[list[float]] = []
    for lineno, line in enumerate(lines, 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        parts = line.replace(",", " ").split()
        if len(parts) != 8:
            raise FormatError(f"{p}:{lineno}: expected 8 columns 't tx ty tz qx qy qz qw', got {len(parts)}")
        try:
            stamps.append(_seconds_text_to_ns(parts[0]))
            values.append([float(v) for v in parts[1:]])
        except ValueError as err:
            raise FormatError(f"{p}:{lineno}: not a number ({err})") from err
    if not stamps:
        raise FormatError(f"{p}: TUM file has no poses")
    arr = np.asarray(values)
    if not np.all(np.isfinite(arr)):
        bad = int(np.flatnonzero(~np.isfinite(arr).all(axis=1))[0])
        raise FormatError(f"{p}: pose {bad} has NaN or inf")
    norms = np.linalg.norm(arr[:, 3:], axis=1)
    off = np.abs(norms - 1.0)
    if np.any(off > QUATERNION_NORM_TOLERANCE):
        bad = int(np.argmax(off))
        raise FormatError(f"{p}: pose {bad} has a quaternion of norm {norms[bad]:.6g}, expected 1 (columns "
                          "'t tx ty tz qx qy qz qw')")
    return np.asarray(stamps, dtype=np.int64), poses_from_tq(arr[:, :3], arr[:, 3:] / norms[:, None])


def format_tum(stamps_ns: NDArray[np.int64], T_world_body: NDArray[np.float64], comment: str = "") -> str:
    """TUM text for stamps (N,) and poses (N,4,4)."""
    stamps = np.asarray(stamps_ns, dtype=np.int64)
    t, q = tq_from_poses(T_world_body)
    if len(stamps) != len(t):
        raise FormatError(f"TUM: {len(stamps)} stamps for {len(t)} poses")
    head = "".join(f"# {c}\n" for c in comment.splitlines()) if comment else ""
    body = "".join(
        f"{s} {p[0]:.6f} {p[1]:.6f} {p[2]:.6f} {r[0]:.9f} {r[1]:.9f} {r[2]:.9f} {r[3]:.9f}\n"
        for s, p, r in zip(stamps_ns_to_text(stamps), t, q, strict=True)
    )
    return head + body


def write_tum(path: str | os.PathLike[str], stamps_ns: NDArray[np.int64], T_world_body: NDArray[np.float64],
              comment: str = "") -> None:
    """Write a TUM file atomically."""
    write_text_atomic(path, format_tum(stamps_ns, T_world_body, comment))
