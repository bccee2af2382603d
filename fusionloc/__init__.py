"""fusionloc: LiDAR-camera calibration, RGB + range datasets and CNN relocalization."""

__version__ = "0.1.0"
