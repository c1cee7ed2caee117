"""Typed errors of the package.

Every public function validates its input at the boundary and raises one of these, with a
message that says what was wrong and what to do about it.  All derive from
:class:`StereoFisheyeError`; the input errors also derive from :class:`ValueError` so that
generic ``except ValueError`` handlers keep working.

One fault, one type, wherever it is found:

==============================================================  ===================
fault                                                           error
==============================================================  ===================
an argument of the wrong type, shape, range or kind (a circle   InputError
grid given to the checkerboard detector, an unknown option)
an image whose size differs from the camera's / rig's           InputError
an output that is an input, exists (without ``--overwrite``),   InputError
is a folder, or cannot be written there
one image or folder given as both sides                         InputError / MeasurementError (measure)
an implausible rig baseline or target spacing on loading        InputError
a file that is missing, unreadable, malformed, hostile, too     FileFormatError
large, or an image refused by its header or its decoder
a malformed camera / rig / target / detection dictionary        FileFormatError
an unknown lens model or physically invalid parameters          ModelError
a detector that cannot work on what it was given (a grid that   DetectionError
cannot fit the image); "no target found" is ``None``, not an
error
calibration that cannot give a trustworthy result (too few      CalibrationError
views, a fit that did not converge, an implausible rig)
a pair that cannot be measured (target not in view, two boards  MeasurementError
in view, too few common points, images that do not fit)
==============================================================  ===================

File-system errors (permissions, a full disk) stay :class:`OSError`; the command line turns them,
like every error above, into one line naming the file, with exit status 2.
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
