"""The attention pipeline with ``hlo_profile.py``'s window orders and forward fills, in one process: the
package's (``gather``), ``doubled``, ``pair`` and ``doubled-pair``; the shipped checkpoint,
``predict_every = 10``, a deadband sender, episodes vmapped (``../window-tokens/pipe_ab.py``'s episodes).

    python results/bench/window-fill-scan/pipe_variants.py --out FILE [--episodes 16] [--slots 2500] [--calls 6]

Checks the outputs bit for bit against the package's, then times whole episodes alternated. Writes FILE.
"""

import os

os.environ.setdefault("JAX_DEFAULT_MATMUL_PRECISION", "highest")

import sys  # noqa: E402
from pathlib import Path  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[3]))
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "window-tokens"))
sys.path.insert(0, str(Path(__file__).resolve().parent))

import hlo_profile  # noqa: E402  (the variants)
import pipe_ab  # noqa: E402  (the episodes and the side-by-side timing)
from xsys_jax.predictor import load  # noqa: E402
from xsys_jax.system import reconstruction as R  # noqa: E402


def main(argv) -> int:
    a = pipe_ab.arguments(argv, __doc__.splitlines()[0], 16, 2500, 6)
    _, episode, args = pipe_ab.setup(a.episodes, a.slots)
    pred = load.load_predictor()[0]
    progs = {}
    for name, (order, fill) in hlo_profile.VARIANTS.items():
        R._in_window_order, R._forward_fill = order, fill  # read while the program is traced
        try:
            progs[name] = episode(pred).lower(*args).compile()
        finally:
            R._in_window_order, R._forward_fill = hlo_profile.GATHER, hlo_profile.FILL
        print(f"compiled {name}", flush=True)
    pipe_ab.compare(progs, args, a, sys.argv[0], argv)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
