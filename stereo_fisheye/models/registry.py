"""The registry of lens models: name -> :class:`~stereo_fisheye.models.base.LensModel`.

A model family registers itself when its module is imported (``stereo_fisheye.models`` imports
them all); a variable-size family (e.g. ``kannala_brandt`` with 1-5 polynomial terms) registers
its variants keyed by parameter count.  Adding a model is adding one entry: the conformance test
covers every entry without being edited.
"""

from __future__ import annotations

import copyreg
import pickle

from ..errors import ModelError
from .base import LensModel

REGISTRY: dict[str, LensModel] = {}
# Models with a variable number of parameters: name -> {n_params: model}
_VARIANTS: dict[str, dict[int, LensModel]] = {}


def register_model(model: LensModel, variants: dict[int, LensModel] | None = None) -> None:
    """Add a model to the registry (optionally with variants keyed by parameter count).

    A registered model pickles as its name and size (its functions may be closures): another
    process gets its own registry's entry (e.g. the rig calibration's forked sides send results back).
    """
    if not isinstance(model, LensModel):
        raise ModelError(f"a registry entry must be a LensModel, got {type(model).__name__}")
    REGISTRY[model.name] = model
    if variants:
        _VARIANTS[model.name] = dict(variants)
    for m in (model, *(variants or {}).values()):
        copyreg.pickle(type(m), _reduce_model)


def _reduce_model(model: LensModel):
    try:
        entry = get_model(model.name, n_params=model.n_params)
    except ModelError:
        entry = None
    if entry is None or type(entry) is not type(model) or entry.param_names != model.param_names:
        raise pickle.PicklingError(f"lens model {model.name!r} ({model.n_params} parameters) is not a registry entry: "
                                   "it cannot be sent to another process")
    return get_model, (model.name, model.n_params)


def model_variants(name: str) -> dict[int, LensModel]:
    """The variants of a variable-size model keyed by parameter count ({} for fixed-size models)."""
    get_model(name)  # unknown names raise
    return dict(_VARIANTS.get(name, {}))


def list_models() -> list[str]:
    """Names of every registered lens model."""
    return sorted(REGISTRY)


def get_model(name: str, n_params: int | None = None, n_terms: int | None = None) -> LensModel:
    """The registry entry for ``name``.

    ``n_terms`` picks the number of polynomial terms of a variable-size model (``kannala_brandt``
    and ``kannala_brandt_decentered``: 1-5); ``n_params`` picks the variant that takes that many
    parameters (how a parameter vector selects it).

    Raises
    ------
    ModelError
        For an unknown name, or a parameter count / term count the model does not have.
    """
    if not isinstance(name, str) or name not in REGISTRY:
        raise ModelError(f"unknown lens model {name!r}; known models: {', '.join(list_models())}")
    variants = _VARIANTS.get(name)
    if n_terms is not None:
        by_terms = {m.n_terms: m for m in (variants or {}).values()}
        ok = isinstance(n_terms, (int, float)) and not isinstance(n_terms, bool) and int(n_terms) == n_terms
        if not by_terms or not ok or int(n_terms) not in by_terms:
            having = [n for n in list_models() if _VARIANTS.get(n)]
            raise ModelError(f"n_terms={n_terms!r}: model {name!r} has "
                             + (f"{min(by_terms)}..{max(by_terms)} polynomial terms" if by_terms else
                                f"no variants; only {', '.join(having)} have 1..5 polynomial terms"))
        return by_terms[int(n_terms)]
    if n_params is not None and variants is not None:
        if n_params not in variants:
            counts = sorted(variants)
            raise ModelError(
                f"model {name!r} takes one of {counts} parameters "
                f"({', '.join(str(m.param_names) for m in variants.values())}); got {n_params}"
            )
        return variants[n_params]
    return REGISTRY[name]
