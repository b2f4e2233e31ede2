"""A predictor checkpoint as a pipeline plug-in: ``load_predictor`` gives the
:class:`~xsys_jax.system.prediction.Predictor` and its params."""

from __future__ import annotations

from pathlib import Path

from xsys_jax.predictor import informer
from xsys_jax.system import prediction

__all__ = ["DEFAULT_CHECKPOINT", "load_predictor", "attention_predictor"]

DEFAULT_CHECKPOINT = "data/predictor.npz"  # inside the package


def load_predictor(path: str | Path | None = None):
    """``(Predictor, params)`` from a checkpoint (default: the one shipped in the package): plug the first
    into ``Pipeline.build(..., predictor=)`` and the second into ``EpisodeParams(predictor=)``."""
    from importlib import resources

    path = Path(path) if path else Path(str(resources.files("xsys_jax").joinpath(DEFAULT_CHECKPOINT)))
    params, mcfg, norm, meta = informer.load(path)
    return attention_predictor(mcfg), (params, norm)


def attention_predictor(mcfg: informer.InformerConfig) -> prediction.Predictor:
    def fn(p, window):
        params, norm = p
        return informer.apply(params, mcfg, norm, window)

    return prediction.from_window("attention", fn, mcfg.h)
