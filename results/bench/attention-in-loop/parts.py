"""The attention predictor's work at one predicting slot, in parts: the server's window reconstruction
(``reconstruction.window``, the step before the network), the shipped model's forecast
(``informer.apply``), its network alone (``informer.forward_tokens`` on the tokens ``apply`` makes) and
the window and forecast as one program, side by side in one process.

    python results/bench/attention-in-loop/parts.py --out DIR [--sizes 880 4096] [--calls 20]

For each size N (episodes; 880 is the validating round of the paper layout, 10 seeds x (80 + 8)
episodes): N reconstruction histories of ``W_l`` stamps per joint, each joint's ring holding a packet in
5 % of its slots (stamps and values drawn once, seed 0; the work does not depend on the values), and the
two newest samples. Each part is compiled apart (``compile_s``), called twice, then the parts are called
in turn, ``--calls`` rounds, each call waited for. Writes ``DIR/parts.json`` (command, device, JAX
version, date, rows of median and all times in ms).
"""

import os

os.environ.setdefault("JAX_DEFAULT_MATMUL_PRECISION", "highest")

import argparse  # noqa: E402
import datetime  # noqa: E402
import json  # noqa: E402
import statistics  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[3]))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from xsys_jax.predictor import informer, load  # noqa: E402
from xsys_jax.system import reconstruction as R  # noqa: E402


def histories(n: int, joints: int, w_l: int, t0: int, seed: int = 0):
    """``n`` rings of ``w_l + 1`` entries per joint, a packet in 5 % of the slots before ``t0``."""
    rng = np.random.default_rng(seed)
    size = w_l + 1
    grid = np.arange(t0 - w_l, t0)
    got = rng.random((n, joints, w_l)) < 0.05
    stamp = np.full((n, joints, size), -1, np.int32)
    value = np.zeros((n, joints, size), np.float32)
    stamp[:, :, grid % size] = np.where(got, grid, -1)
    value[:, :, grid % size] = np.where(got, np.sin(grid / 300.0), 0.0).astype(np.float32)
    newest = np.where(got, grid, -1).max(axis=-1).astype(np.int32)
    hist = R.History(jnp.asarray(stamp), jnp.asarray(value), jnp.full((n, joints), t0 - w_l - 3, jnp.int32),
                     jnp.zeros((n, joints), jnp.float32))
    rec = R.Received(jnp.asarray(newest), jnp.ones((n, joints)), jnp.asarray(newest - 20), jnp.ones((n, joints)),
                     jnp.zeros((n, joints), jnp.int32))
    return hist, rec


def main(argv) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", required=True)
    ap.add_argument("--sizes", type=int, nargs="+", default=[880, 4096])
    ap.add_argument("--calls", type=int, default=20)
    args = ap.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    path = Path(load.__file__).parent.parent / load.DEFAULT_CHECKPOINT
    params, mcfg, norm, _ = informer.load(path)
    joints, w_p, t0 = mcfg.num_joints, mcfg.w_p, 5000
    w_l = w_p

    def window(h, r, q):
        return jax.vmap(lambda h, r, q: R.window(h, r, jnp.int32(t0), w_p, q))(h, r, q)

    def tokens(x):  # what apply hands forward_tokens ("mixture" head)
        std = norm.std
        xn = (x - norm.mean) / std
        ex = informer.experts(mcfg, x)
        rel = (ex - x[..., -1:, :, None]) / std[..., None]
        ex_tokens = informer.decimate(rel.reshape(rel.shape[:-2] + (-1,)), mcfg.token_slots)
        return informer.decimate(xn, mcfg.token_slots), ex_tokens

    parts = {
        "window": jax.jit(window),
        "apply": jax.jit(lambda x: informer.apply(params, mcfg, norm, x)),
        "forward_tokens": jax.jit(lambda tk, ex: informer.forward_tokens(params, mcfg, tk, ex)),
        "window_and_apply": jax.jit(lambda h, r, q: informer.apply(params, mcfg, norm, window(h, r, q))),
    }
    device = jax.devices()[0]
    doc = dict(command="python " + " ".join([sys.argv[0]] + argv), device=f"{device.platform} ({device.device_kind})",
               jax_version=jax.__version__, date=datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
               window_slots=w_p, joints=joints, rows=[])
    for n in args.sizes:
        hist, rec = histories(n, joints, w_l, t0)
        init = jnp.zeros((n, joints), jnp.float32)
        x = jax.jit(lambda *a: window(*a))(hist, rec, init)
        tk, ex = jax.jit(tokens)(x)
        inputs = {"window": (hist, rec, init), "apply": (x,), "forward_tokens": (tk, ex),
                  "window_and_apply": (hist, rec, init)}
        compile_s = {}
        for name, f in parts.items():
            t = time.perf_counter()
            f.lower(*inputs[name]).compile()
            compile_s[name] = time.perf_counter() - t
            for _ in range(2):
                jax.block_until_ready(f(*inputs[name]))
            print(f"{name} N={n}: compiled in {compile_s[name]:.1f} s", flush=True)
        times = {name: [] for name in parts}
        for _ in range(args.calls):
            for name, f in parts.items():
                t = time.perf_counter()
                jax.block_until_ready(f(*inputs[name]))
                times[name].append((time.perf_counter() - t) * 1e3)
        for name in parts:
            row = dict(part=name, episodes=n, compile_s=compile_s[name], median_ms=statistics.median(times[name]),
                       times_ms=times[name])
            doc["rows"].append(row)
            print(json.dumps({k: v for k, v in row.items() if k != "times_ms"}), flush=True)
        (out / "parts.json").write_text(json.dumps(doc, indent=1) + "\n")
    print(f"wrote {out / 'parts.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
