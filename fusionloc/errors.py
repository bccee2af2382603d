"""The one exception tree of fusionloc.

Every error a user can cause derives from :class:`FusionlocError`; the command-line
programs print these in one line and exit with status 1. Low-level errors are
translated at the boundary with ``raise ... from err``.
"""

from __future__ import annotations


class FusionlocError(Exception):
    """Base of every error fusionloc reports to a user."""


class InputError(FusionlocError):
    """A file, argument or array does not have the expected content or shape."""


class FormatError(InputError):
    """A file (YAML, KITTI txt, TUM, manifest) is malformed or misses a field."""


class GeometryError(FusionlocError):
    """Geometry is degenerate or invalid (non-orthonormal rotation, unobservable axis)."""


class CalibrationError(FusionlocError):
    """The extrinsic calibration cannot produce a trustworthy result."""


class BagError(FusionlocError):
    """A ROS bag cannot be read, or lacks a topic, field or encoding."""


class DatasetError(FusionlocError):
    """A dataset folder is missing, incomplete or inconsistent."""


class SimulationError(FusionlocError):
    """The rig simulator was given an invalid configuration."""


class TrainingError(FusionlocError):
    """Training or inference cannot go on (bad data, NaN loss, mismatched checkpoint)."""


class FilterError(FusionlocError):
    """The particle filter or pose evaluation was given invalid input."""


class OutputExistsError(FusionlocError):
    """An output exists and ``--overwrite`` was not given."""


class UsageError(FusionlocError):
    """Command-line options that do not go together (the programs exit with status 2, as argparse)."""


class OutputError(FusionlocError):
    """An output cannot be written: a folder where a file goes, a full disk, no permission."""
