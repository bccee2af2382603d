"""Camera images: ``sensor_msgs/Image`` and ``CompressedImage`` to RGB uint8, and the dataset's RGB resize.

Raw encodings rgb8, bgr8, rgba8, bgra8, mono8 and mono16 (``step`` row padding and
``is_bigendian`` honoured; mono16 keeps its high byte); compressed jpeg and png. ``resize_rgb`` is
the one resize both ``build-dataset`` and ``relocalize`` use.
"""

from __future__ import annotations

from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from fusionloc.calib.camera import CameraModel
from fusionloc.errors import BagError, InputError

RAW_ENCODINGS: dict[str, tuple[str, int]] = {
    "rgb8": ("u1", 3), "bgr8": ("u1", 3), "rgba8": ("u1", 4), "bgra8": ("u1", 4),
    "mono8": ("u1", 1), "mono16": ("u2", 1),
}
TO_RGB = {"bgr8": cv2.COLOR_BGR2RGB, "rgba8": cv2.COLOR_RGBA2RGB, "bgra8": cv2.COLOR_BGRA2RGB,
          "mono8": cv2.COLOR_GRAY2RGB}


def _where(source: str) -> str:
    return f"{source}: " if source else ""


def decode_raw_image(msg: Any, source: str = "") -> NDArray[np.uint8]:
    """RGB (H,W,3) uint8 of a ``sensor_msgs/Image``."""
    encoding = str(msg.encoding).lower()
    if encoding not in RAW_ENCODINGS:
        raise BagError(f"{_where(source)}image encoding {msg.encoding!r} is not supported "
                       f"(supported: {', '.join(RAW_ENCODINGS)})")
    code, channels = RAW_ENCODINGS[encoding]
    dtype = np.dtype((">" if msg.is_bigendian else "<") + code)
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    row_bytes = w * channels * dtype.itemsize
    data = np.asarray(msg.data, dtype=np.uint8)
    if step < row_bytes or len(data) < step * h or h <= 0 or w <= 0:
        raise BagError(f"{_where(source)}image data holds {len(data)} bytes, expected {h} rows of "
                       f"step {step} >= {row_bytes} ({w} px x {channels} x {dtype.itemsize} B)")
    pixels = np.ndarray((h, w, channels), dtype=dtype, buffer=data, strides=(step, channels * dtype.itemsize,
                                                                            dtype.itemsize))
    if encoding == "mono16":
        pixels = (pixels >> 8).astype(np.uint8)
        encoding = "mono8"
    if encoding == "rgb8":
        return np.ascontiguousarray(pixels)
    src = np.ascontiguousarray(pixels)
    return np.asarray(cv2.cvtColor(src[..., 0] if encoding == "mono8" else src, TO_RGB[encoding]), dtype=np.uint8)


def decode_compressed_bytes(data: Any, fmt: str, source: str = "") -> NDArray[np.uint8]:
    """RGB (H,W,3) uint8 of jpeg or png bytes; ``fmt`` is the message's ``format`` string."""
    name = str(fmt).lower()
    if "jpeg" not in name and "jpg" not in name and "png" not in name:
        raise BagError(f"{_where(source)}compressed image format {fmt!r} is not supported (supported: jpeg, png)")
    buf = np.frombuffer(data, dtype=np.uint8)
    try:
        image = cv2.imdecode(buf, cv2.IMREAD_COLOR) if buf.size else None
    except cv2.error:  # OpenCV raises on some malformed streams instead of returning None
        image = None
    if image is None:
        raise BagError(f"{_where(source)}compressed image ({fmt}) cannot be decoded")
    return np.asarray(cv2.cvtColor(image, cv2.COLOR_BGR2RGB), dtype=np.uint8)


def decode_compressed_image(msg: Any, source: str = "") -> NDArray[np.uint8]:
    """RGB (H,W,3) uint8 of a ``sensor_msgs/CompressedImage`` (jpeg or png)."""
    return decode_compressed_bytes(np.asarray(msg.data, dtype=np.uint8), msg.format, source)


def decode_image(msg: Any, source: str = "") -> NDArray[np.uint8]:
    """RGB (H,W,3) uint8 of an ``Image`` or ``CompressedImage`` message."""
    if hasattr(msg, "encoding"):
        return decode_raw_image(msg, source)
    return decode_compressed_image(msg, source)


def resize_rgb(image_rgb: NDArray[np.uint8], size_wh: tuple[int, int]) -> NDArray[np.uint8]:
    """The dataset's RGB resize to ``size_wh`` = (W, H).

    Shrinking: area averaging by the largest integer factor that keeps the image at least the
    target size, then bilinear to the target (a scale below 2, so bilinear does not alias);
    enlarging: bilinear.
    """
    if image_rgb.ndim != 3 or image_rgb.shape[2] != 3:
        raise InputError(f"image_rgb: expected (H,W,3), got {image_rgb.shape}")
    h, w = image_rgb.shape[:2]
    w_out, h_out = int(size_wh[0]), int(size_wh[1])
    if (w, h) == (w_out, h_out):
        return image_rgb
    factor = min(w // w_out, h // h_out)
    if factor >= 2:
        image_rgb = np.asarray(cv2.resize(image_rgb, (w // factor, h // factor), interpolation=cv2.INTER_AREA),
                               dtype=np.uint8)
        if image_rgb.shape[:2] == (h_out, w_out):
            return image_rgb
    return np.asarray(cv2.resize(image_rgb, (w_out, h_out), interpolation=cv2.INTER_LINEAR), dtype=np.uint8)


def camera_from_info(msg: Any, source: str = "") -> CameraModel:
    """CameraModel of a ``sensor_msgs/CameraInfo`` (ROS1 ``K``/``D`` or ROS2 ``k``/``d`` fields)."""
    from fusionloc.calib.formats import camera_from_ros

    K9 = msg.K if hasattr(msg, "K") else msg.k
    D = msg.D if hasattr(msg, "D") else msg.d
    return camera_from_ros(int(msg.width), int(msg.height), K9, D, msg.distortion_model,
                           source or "camera_info")
