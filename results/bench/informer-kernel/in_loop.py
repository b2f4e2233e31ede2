"""``experiments/bench.py`` with the attention predictor's network run by the kernel of ``kernel.py``.

    python results/bench/informer-kernel/in_loop.py [--warps 4] [--block-rows 64] [--stages]
        [--products float32|tf32|bf16] -- BENCH ARGUMENTS
    python results/bench/informer-kernel/in_loop.py -- --only scaling --batches 4096 --predictors attention:10 --out DIR
    python results/bench/informer-kernel/in_loop.py -- --only training --scale paper --predictors attention:10 \\
        --time-limit 300 --out DIR

Before anything is traced, ``informer.forward_tokens`` (which ``informer.apply`` calls for every
forecast the server makes) is replaced by ``kernel.forward_tokens``: Triton on a GPU, Pallas's
interpreter on any other platform. The rest of the command is bench.py's, unchanged, and writes its
JSON files (``--out``) as it does.

The traced-program cache (``xsys_jax.program_cache``) keys a program by the package's sources, which
this does not change; the key is given this file's and ``kernel.py``'s sources and the options too, so
that the patched and the shipped programs never read each other's entries.
"""

import os

os.environ.setdefault("JAX_DEFAULT_MATMUL_PRECISION", "highest")

import argparse  # noqa: E402
import hashlib  # noqa: E402
import sys  # noqa: E402

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(os.path.dirname(os.path.dirname(HERE)))
sys.path.insert(0, HERE)
sys.path.insert(0, os.path.join(ROOT, "experiments"))
sys.path.insert(0, ROOT)

import jax  # noqa: E402

import kernel as K  # noqa: E402
from xsys_jax import program_cache  # noqa: E402
from xsys_jax.predictor import informer  # noqa: E402


def patch(num_warps: int = 4, block_rows: int = 64, stages: bool = False, products: str = "float32",
          interpret: bool | None = None) -> None:
    """Route ``informer.forward_tokens`` through the kernel with these options of
    ``kernel.forward_tokens`` (``interpret``: default off the GPU only)."""
    if interpret is None:
        interpret = jax.default_backend() != "gpu"
    options = dict(num_warps=num_warps, block_rows=block_rows, stages=stages, products=products, interpret=interpret)
    shipped = informer.forward_tokens

    def forward_tokens(params, cfg, tokens, expert_tokens=None):
        if not K.fits(cfg):
            return shipped(params, cfg, tokens, expert_tokens)
        return K.forward_tokens(params, cfg, tokens, expert_tokens, **options)

    informer.forward_tokens = forward_tokens
    digest = hashlib.sha256(repr(sorted(options.items())).encode())
    for name in (__file__, K.__file__):
        with open(name, "rb") as f:
            digest.update(f.read())
    source = program_cache._source_digest
    program_cache._source_digest = lambda: source() + "+informer-kernel:" + digest.hexdigest()


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    own, rest = (argv[: argv.index("--")], argv[argv.index("--") + 1:]) if "--" in argv else ([], argv)
    parser = argparse.ArgumentParser(description="bench.py with the Informer's network as one kernel")
    parser.add_argument("--warps", type=int, default=4, help="warps a program (default 4)")
    parser.add_argument("--block-rows", type=int, default=64, choices=[16, 32, 64],
                        help="the largest row block (default 64)")
    parser.add_argument("--stages", action="store_true", help="a kernel a layer (default: one kernel)")
    parser.add_argument("--products", choices=sorted(K.PRODUCTS), default="float32",
                        help="the network's products (default float32)")
    args = parser.parse_args(own)
    patch(num_warps=args.warps, block_rows=args.block_rows, stages=args.stages, products=args.products)
    import bench

    return bench.main(rest)


if __name__ == "__main__":
    sys.exit(main())
