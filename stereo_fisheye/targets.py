"""Planar calibration targets: circle grids (the paper's) and checkerboards.

Board frame: x along a row (increasing column), y down the columns (increasing row), z = 0 on
the board, metres.  Feature ids are ``row * cols + col`` for both kinds.
"""

from __future__ import annotations

import os
from typing import Mapping

import numpy as np

from .errors import FileFormatError, InputError
from .io.files import read_structured, write_text

MAX_GRID = 200  # rows or cols; a larger target file is a mistake or hostile


PLAUSIBLE_SPACING_M = (1e-3, 1.0)  # feature spacings of real targets; outside them a file is refused unless told


class PlanarTarget:
    """Common geometry of grid targets: ``rows x cols`` features at ``spacing`` metres."""

    kind: str = "planar"
    rows: int
    cols: int
    spacing: float

    def _check_grid(self, rows, cols, spacing, what: str) -> None:
        for name, v in (("rows", rows), ("cols", cols)):
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or not (2 <= v <= MAX_GRID):
                raise InputError(f"{self.kind}: {name} must be an integer in 2..{MAX_GRID}, got {v!r}")
        if isinstance(spacing, bool) or not isinstance(spacing, (int, float, np.floating)) or not np.isfinite(spacing) \
                or not (0 < spacing <= 10):
            raise InputError(f"{self.kind}: {what} must be a positive length in metres (<= 10 m), got {spacing!r}")

    @property
    def n_points(self) -> int:
        return self.rows * self.cols

    @property
    def ids(self) -> np.ndarray:
        return np.arange(self.n_points)

    def points(self) -> np.ndarray:
        """(rows * cols, 3) feature positions in the board frame (metres), in id order."""
        r, c = np.divmod(np.arange(self.n_points), self.cols)
        return np.stack([c * self.spacing, r * self.spacing, np.zeros(self.n_points)], axis=-1)

    def row_col(self, ids) -> tuple[np.ndarray, np.ndarray]:
        return np.divmod(np.asarray(ids, dtype=int), self.cols)

    def lines(self) -> list[np.ndarray]:
        """Id arrays of every row, then every column (collinear features)."""
        g = np.arange(self.n_points).reshape(self.rows, self.cols)
        return [g[r] for r in range(self.rows)] + [g[:, c] for c in range(self.cols)]

    def center(self) -> np.ndarray:
        return np.array([(self.cols - 1) * self.spacing / 2, (self.rows - 1) * self.spacing / 2, 0.0])

    @property
    def extent(self) -> tuple[float, float]:
        """(width, height) of the feature grid in metres."""
        return (self.cols - 1) * self.spacing, (self.rows - 1) * self.spacing

    def __eq__(self, other) -> bool:
        return type(self) is type(other) and self.to_dict() == other.to_dict()

    def to_dict(self) -> dict:  # pragma: no cover - interface
        raise NotImplementedError

    def describe(self) -> str:  # pragma: no cover - interface
        raise NotImplementedError


class CircleGridTarget(PlanarTarget):
    """A symmetric grid of ``rows x cols`` circles, centres at ``(col * pitch, row * pitch, 0)``.

    Parameters
    ----------
    rows, cols : int
    pitch : float   centre-to-centre distance (m)
    radius : float  circle radius (m), less than pitch / 2
    """

    kind = "circle_grid"

    def __init__(self, rows: int, cols: int, pitch: float, radius: float):
        self._check_grid(rows, cols, pitch, "pitch")
        if isinstance(radius, bool) or not isinstance(radius, (int, float, np.floating)) or not np.isfinite(radius) \
                or not (0 < radius < pitch / 2):
            raise InputError(f"circle_grid: radius must be in (0, pitch/2 = {pitch / 2}) metres, got {radius!r}")
        self.rows, self.cols, self.pitch, self.radius = int(rows), int(cols), float(pitch), float(radius)
        self.spacing = self.pitch

    def to_dict(self) -> dict:
        return {"type": self.kind, "rows": self.rows, "cols": self.cols, "pitch": self.pitch, "radius": self.radius}

    def describe(self) -> str:
        """For a person: ``circle grid 7 x 9, pitch 40 mm, radius 12 mm``."""
        return (f"circle grid {self.rows} x {self.cols}, pitch {self.pitch * 1e3:g} mm, "
                f"radius {self.radius * 1e3:g} mm")

    def __repr__(self) -> str:
        return f"CircleGridTarget(rows={self.rows}, cols={self.cols}, pitch={self.pitch}, radius={self.radius})"


class CheckerboardTarget(PlanarTarget):
    """A checkerboard of ``rows x cols`` inner corners, corner ``(col * square, row * square, 0)``."""

    kind = "checkerboard"

    def __init__(self, rows: int, cols: int, square: float):
        self._check_grid(rows, cols, square, "square")
        self.rows, self.cols, self.square = int(rows), int(cols), float(square)
        self.spacing = self.square

    def to_dict(self) -> dict:
        return {"type": self.kind, "rows": self.rows, "cols": self.cols, "square": self.square}

    def describe(self) -> str:
        """For a person: ``checkerboard 6 x 9 inner corners, squares of 25 mm``."""
        return f"checkerboard {self.rows} x {self.cols} inner corners, squares of {self.square * 1e3:g} mm"

    def __repr__(self) -> str:
        return f"CheckerboardTarget(rows={self.rows}, cols={self.cols}, square={self.square})"


_KINDS = {
    "circle_grid": (CircleGridTarget, ("rows", "cols", "pitch", "radius")),
    "checkerboard": (CheckerboardTarget, ("rows", "cols", "square")),
}


def target_from_dict(d: Mapping) -> PlanarTarget:
    """A target from its dictionary (``{type: circle_grid, rows, cols, pitch, radius}`` etc.)."""
    if not isinstance(d, Mapping):
        raise FileFormatError(f"a target must be a mapping with a 'type', got {type(d).__name__}")
    kind = d.get("type")
    if kind not in _KINDS:
        raise FileFormatError(f"unknown target type {kind!r}; expected one of {sorted(_KINDS)}")
    cls, keys = _KINDS[kind]
    missing = [k for k in keys if k not in d]
    extra = [k for k in d if k not in keys and k not in ("type", "name", "description", "units")]
    if missing or extra:
        raise FileFormatError(f"{kind} target needs {list(keys)} (metres); missing {missing}, unknown {extra}")
    if d.get("units", "m") not in ("m", "metres", "meters"):
        raise FileFormatError(f"target units must be metres, got {d.get('units')!r}")
    try:
        return cls(*(d[k] for k in keys))
    except InputError as exc:
        raise FileFormatError(str(exc)) from exc


def load_target(path: str | os.PathLike, *, check_plausible: bool = True) -> PlanarTarget:
    """Read a target definition from a YAML or JSON file (``yaml.safe_load``).

    With ``check_plausible`` (the default) a target whose spacing lies outside
    :data:`PLAUSIBLE_SPACING_M` (1 mm to 1 m: a file in millimetres, or a typo) is refused with
    :class:`InputError` naming the file; ``check_plausible=False`` (``--allow-implausible``) takes it.
    """
    d = read_structured(path, "target file")
    try:
        target = target_from_dict(d)
    except FileFormatError as exc:
        raise FileFormatError(f"{path}: {exc}") from exc
    except (OverflowError, TypeError) as exc:
        raise FileFormatError(f"{path}: not a valid target file ({exc})") from exc
    lo, hi = PLAUSIBLE_SPACING_M
    if check_plausible and not lo <= target.spacing <= hi:
        raise InputError(f"{path}: a {target.kind} spacing of {target.spacing:g} m is outside {lo * 1e3:g} mm - {hi:g} m; "
                         "target files hold metres (pass --allow-implausible / check_plausible=False if it is meant)")
    return target


def save_target(target: PlanarTarget, path: str | os.PathLike) -> None:
    import yaml

    write_text(path, yaml.safe_dump(target.to_dict(), sort_keys=False))
