"""Lens models: the interface, the registry and one module per model family.

Owns: :class:`~.base.LensModel` (the complete interface every model implements), the registry
(:func:`get_model`, :func:`list_models`, :func:`model_variants`, :func:`register_model`) and the
families: ``radial`` (the five classic projections of Zhao 2019, eqs 4-8, and the Kannala-Brandt
polynomial, eq 9), ``decentered`` (Kannala-Brandt plus Brown's decentring terms, Zhao §3.2),
``spline`` (Kannala-Brandt plus a smooth B-spline correction field), ``pinhole_brown`` (the photogrammetric model of eqs 1-3, for comparison) and ``latlon`` (the
output camera of wide-angle rectification).

May import: :mod:`stereo_fisheye.errors` only.  Importing this package registers every family.
"""

from __future__ import annotations

from .base import COMMON_PARAMS, LensModel, as_pixels, as_points
from .decentered import DECENTERED_KB, DecenteredKB
from .latlon import LATLON, LATLON_MODEL, LatLonModel
from .pinhole_brown import PINHOLE_BROWN, PinholeBrown
from .radial import (
    CLASSIC_MODELS,
    KANNALA_BRANDT,
    KB_MAX_TERMS,
    RadialModel,
    classic_unit_radius,
    kb_monotonic_limit,
)
from .registry import REGISTRY, get_model, list_models, model_variants, register_model
from .spline import SPLINE, SPLINE_KB, SplineKB

__all__ = [
    "COMMON_PARAMS", "LensModel", "as_pixels", "as_points",
    "REGISTRY", "get_model", "list_models", "model_variants", "register_model",
    "CLASSIC_MODELS", "KANNALA_BRANDT", "KB_MAX_TERMS", "RadialModel", "classic_unit_radius", "kb_monotonic_limit",
    "DECENTERED_KB", "DecenteredKB", "SPLINE", "SPLINE_KB", "SplineKB", "PINHOLE_BROWN", "PinholeBrown", "LATLON", "LATLON_MODEL", "LatLonModel",
]
