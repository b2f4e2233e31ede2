"""The attention model's inputs two ways, side by side: ``reconstruction.window`` then the model's own
reading of it (``window``: ``decimate`` of the window, and its values at the four slots the mixture's
experts read), against ``reconstruction.window_means`` straight from the ring (``tokens``); each alone and followed by
the whole forecast (``+apply``: ``informer.apply`` on the window, :func:`apply_inputs` on the inputs;
``window+apply_inputs``: the window's own inputs into :func:`apply_inputs`;
``window+apply_normalised_window``: :func:`apply_normalised_window`, which normalises the 2,000 slots
before decimating them, as ``informer.apply`` did before it normalised the 40 token means instead),
vmapped over seeds and episodes as in the rollout, with the shipped checkpoint.

    python results/bench/window-tokens/bench_tokens.py --out FILE [--seeds 10] [--episodes 88] [--calls 20]

The rings are random (per joint a packet rate from none to every slot, stale entries, an anchor or none).
Checks the largest difference of the inputs and of the forecasts first, then times each variant, every
call waited for, the variants alternated. Writes FILE (JSON: command, device, date, rows).
"""

import os

os.environ.setdefault("JAX_DEFAULT_MATMUL_PRECISION", "highest")

import argparse  # noqa: E402
import statistics  # noqa: E402
import sys  # noqa: E402
from pathlib import Path  # noqa: E402

ROOT = Path(__file__).resolve().parents[3]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "results" / "bench"))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import micro_common  # noqa: E402

from xsys_jax.predictor import informer, load  # noqa: E402
from xsys_jax.system import reconstruction as R  # noqa: E402


def random_state(rng, n: int, joints: int, w_l: int, t0: int):
    """``n`` episodes' rings, their two newest samples and initial poses."""
    size = w_l + 1
    grid = np.arange(t0 - w_l, t0)
    rate = rng.choice([0.0, 0.0005, 0.01, 0.05, 0.5, 1.0], size=(n, joints))
    got = rng.random((n, joints, w_l)) < rate[..., None]
    phase = rng.random((n, joints, 1)) * 6
    sig = (np.sin(grid / 300.0 + phase) * 1.5 + rng.normal(0, 0.01, (n, joints, w_l))).astype(np.float32)
    stamp = np.full((n, joints, size), -1, np.int32)
    value = np.zeros((n, joints, size), np.float32)
    stamp[:, :, grid % size] = np.where(got, grid, -1)
    value[:, :, grid % size] = np.where(got, sig, 0.0)
    stale = (~got) & (rng.random((n, joints, w_l)) < 0.1)  # an older stamp left in the entry: not a sample
    stamp[:, :, grid % size] = np.where(stale, grid - size, stamp[:, :, grid % size])
    has_anchor = rng.random((n, joints)) < 0.6
    a_st = np.where(has_anchor, t0 - w_l - 1 - rng.integers(0, 500, (n, joints)), -1).astype(np.int32)
    a_v = rng.normal(0, 1, (n, joints)).astype(np.float32)
    st = np.where(got, grid, -1)
    s1 = st.max(-1)
    s2 = np.where(st == s1[..., None], -1, st).max(-1)
    at = lambda s: np.where(s >= 0, np.take_along_axis(sig, np.maximum(s - grid[0], 0)[..., None], -1)[..., 0], 0)  # noqa: E731
    none = s1 < 0
    rec = R.Received(jnp.asarray(np.where(none, a_st, s1).astype(np.int32)),
                     jnp.asarray(np.where(none, a_v, at(s1)).astype(np.float32)),
                     jnp.asarray(s2.astype(np.int32)), jnp.asarray(at(s2).astype(np.float32)),
                     jnp.zeros((n, joints), jnp.int32))
    hist = R.History(jnp.asarray(stamp), jnp.asarray(value), jnp.asarray(a_st), jnp.asarray(a_v))
    return hist, rec, jnp.asarray(rng.normal(0, 1, (n, joints)).astype(np.float32))


def points_of(cfg) -> tuple[int, ...]:
    """The window slots the mixture head reads besides the token means, as offsets from its end."""
    return informer.input_points(cfg)


def apply_inputs(params, cfg, norm, token_means, values):
    """The forecast from a window's token means and its values at :func:`points_of`."""
    return informer.apply_inputs(params, cfg, norm, token_means, values)


def apply_normalised_window(params, cfg, norm, x):
    """``informer.apply`` ("mixture" head) as it was before it decimated first: the whole window
    normalised, then decimated, and the experts' points sliced from the window one by one."""
    std = informer._lead(norm.std, x.ndim)
    xn = (x - informer._lead(norm.mean, x.ndim)) / std
    span = cfg.mixture_span
    values = jnp.concatenate([x[..., -1:, :], x[..., -2:-1, :], x[..., -1 - span:-span, :],
                              x[..., -1 - 2 * span:-2 * span, :]], axis=-2)
    return informer._apply_mixture(params, cfg, informer.decimate(xn, cfg.token_slots), values, std)


def main(argv) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", required=True)
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--episodes", type=int, default=88)
    ap.add_argument("--calls", type=int, default=20)
    args = ap.parse_args(argv)
    params, cfg, norm, _ = informer.load(Path(load.__file__).parent.parent / load.DEFAULT_CHECKPOINT)
    if cfg.baseline != "mixture" or cfg.mixture_offsets:
        raise SystemExit("bench_tokens.py: the checkpoint's head must be the mixture without offsets")
    joints, w_p, t0, s, e = cfg.num_joints, cfg.w_p, 5000, args.seeds, args.episodes
    hist, rec, init = random_state(np.random.default_rng(0), s * e, joints, w_p, t0)
    shape = lambda a: a.reshape((s, e) + a.shape[1:])  # noqa: E731
    state = jax.tree_util.tree_map(shape, (hist, rec, init))
    pts = points_of(cfg)

    def batched(fn):
        return jax.jit(jax.vmap(jax.vmap(fn)))

    def window_inputs(h, r, q):
        x = R.window(h, r, jnp.int32(t0), w_p, q)
        return informer.decimate(x, cfg.token_slots), x[jnp.array(pts)]

    def tokens_inputs(h, r, q):
        return R.window_means(h, r, jnp.int32(t0), w_p, q, cfg.token_slots, pts)

    progs = {
        "window": batched(window_inputs),
        "tokens": batched(tokens_inputs),
        "window+apply": batched(lambda h, r, q: informer.apply(params, cfg, norm, R.window(h, r, jnp.int32(t0), w_p, q))),
        "tokens+apply": batched(lambda h, r, q: apply_inputs(params, cfg, norm, *tokens_inputs(h, r, q))),
        "window+apply_inputs": batched(lambda h, r, q: apply_inputs(params, cfg, norm, *window_inputs(h, r, q))),
        "window+apply_normalised_window": batched(lambda h, r, q: apply_normalised_window(
            params, cfg, norm, R.window(h, r, jnp.int32(t0), w_p, q))),
    }
    a_in, b_in = (jax.device_get(progs[k](*state)) for k in ("window", "tokens"))
    a_f, b_f, c_f, d_f = (np.asarray(progs[k](*state)) for k in
                          ("window+apply", "tokens+apply", "window+apply_inputs", "window+apply_normalised_window"))
    diff = dict(window_inputs_forecast_max_abs=float(np.max(np.abs(a_f - c_f))),
                normalised_window_forecast_max_abs=float(np.max(np.abs(a_f - d_f))),
                token_means_max_abs=float(np.max(np.abs(a_in[0] - b_in[0]))),
                values_max_abs=float(np.max(np.abs(a_in[1] - b_in[1]))),
                forecast_max_abs=float(np.max(np.abs(a_f - b_f))),
                forecast_rms=float(np.sqrt(np.mean((a_f - b_f) ** 2))))
    print(" ".join(f"{k} {v:.3g}" for k, v in diff.items()), flush=True)
    times = micro_common.alternated({k: (lambda f=f: f(*state)) for k, f in progs.items()}, args.calls)
    rows = [dict(variant=k, median_ms=1e3 * statistics.median(v), times_ms=[1e3 * x for x in v]) for k, v in times.items()]
    for r in rows:
        print(f"{r['variant']:>14}: {r['median_ms']:.3f} ms", flush=True)
    micro_common.write(args.out, sys.argv[0], argv, seeds=s, episodes=e, window_slots=w_p, token_slots=cfg.token_slots,
                       points=pts, difference=diff, rows=rows)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
