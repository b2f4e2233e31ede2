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
    """The model in the pipeline, fed the window's block means and values at its head's points straight
    from the server's ring (``informer.apply_inputs``)."""
    def fn(p, means, values):
        params, norm = p
        return informer.apply_inputs(params, mcfg, norm, means, values)

    return prediction.from_window_means("attention", fn, mcfg.h, mcfg.token_slots, informer.input_points(mcfg))
