"""Typed errors of the package.

Every public function validates its input at the boundary and raises one of these, with a
message that says what was wrong and what to do about it.  All derive from
:class:`StereoFisheyeError`; the input errors also derive from :class:`ValueError` so that
generic ``except ValueError`` handlers keep working.
"""

from __future__ import annotations


class StereoFisheyeError(Exception):
    """Base class of every error raised on purpose by stereo_fisheye."""


class InputError(StereoFisheyeError, ValueError):
    """An argument has the wrong shape, dtype, range or is not finite."""


class ModelError(StereoFisheyeError, ValueError):
    """A lens model name or parameter vector is unknown, incomplete or physically invalid."""


class FileFormatError(StereoFisheyeError, ValueError):
    """A camera, rig, target or data file is malformed, incomplete or hostile."""


class DetectionError(StereoFisheyeError):
    """A detector was given something it cannot work on (not: 'no target found', that is None)."""


class CalibrationError(StereoFisheyeError):
    """Calibration cannot produce a trustworthy result; the message names the view and the reason."""


class MeasurementError(StereoFisheyeError):
    """A stereo measurement cannot be made (too few common points, target not in view, ...)."""
