"""Train the predictor at the shipped settings (``--scale cpu``) with another network.

    python results/predictor/compact/train_compact.py NAME OUT [SEED]

NAME is one of VARIANTS (InformerConfig overrides on top of ``TrainSettings.model``, the shipped
network's): ``previous``, the network shipped until 2026-12-25 (200 tokens of 10 slots, width 64, two
encoder layers); ``t20-d32``, 100 tokens of 20 slots at width 32 with two encoder layers;
``t50-d32-e1``, the shipped one. The data, seed, epochs and evaluation are those of ``python -m xsys_jax
train-predictor --scale cpu``, so OUT's ``predictor_eval.md`` compares with
``results/predictor/predictor_eval.md`` table by table (``compare.py``).
"""

import dataclasses
import sys
from pathlib import Path

from xsys_jax.config import Config
from xsys_jax.predictor import train as T

VARIANTS = {
    "previous": dict(token_slots=10, label_tokens=20, d_model=64, num_heads=4, d_ff=128, encoder_layers=2),
    "t20-d32": dict(token_slots=20, label_tokens=10, d_model=32, num_heads=2, d_ff=64, encoder_layers=2),
    "t50-d32-e1": {},
}


def main(name: str, out: str, seed: str = "0") -> None:
    s = T.SCALES["cpu"]
    s = dataclasses.replace(s, model=tuple(dict(s.model, **VARIANTS[name]).items()))
    out = Path(out)
    cfg = dataclasses.replace(Config(), seed=int(seed))
    T.train(cfg, s, out, f"python results/predictor/compact/train_compact.py {name} {out} {seed}",
            out / "predictor.npz")


if __name__ == "__main__":
    main(*sys.argv[1:])
