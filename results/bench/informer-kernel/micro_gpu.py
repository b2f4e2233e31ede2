"""The shipped Informer's network on a GPU: XLA's ``jax.jit(informer.forward_tokens)`` against the kernel
of ``kernel.py`` (one kernel or one a layer, float32, TF32 or bfloat16 products), side by side in one
process.

    python results/bench/informer-kernel/micro_gpu.py --out DIR [--sizes 800 4096] [--calls 20]
        [--variants xla xla-tf32 kernel-w8-s-tf32 kernel-w4-s-tf32 kernel-w8-s-bf16 ...] [--no-queries]

For each batch size N: N windows of 2,000 slots cut evenly from every shipped human recording
(``xsys_jax/data/human_arm_adl.npz``), normalised and decimated into the network's tokens and expert
tokens as ``informer.apply`` makes them. Variants: ``xla`` (float32), ``xla-tf32`` and ``xla-bf16``
(XLA's products at those default precisions), ``xla-bf16-net`` (the parameters, tokens and activations in
bfloat16, XLA's products); ``kernel-wW`` (W warps a program, row blocks of 64, one
kernel, float32), with the parts ``-rR`` (row blocks of R rows), ``-s`` (a kernel a layer), ``-tf32``
or ``-bf16`` (the products in that format) in that order, the weights prepared once (``kernel.prepare``);
a ``-params`` suffix pads the weights in each call (``forward_tokens``'s contract). Each is compiled apart (``compile_s``: lowering and compilation), called twice, then the
variants are called in turn, ``--calls`` rounds, each call waited for; the rows hold the median and all
times. Every output is compared with float32 XLA's (max absolute difference) and, at the first size,
its selected ProbSparse queries with XLA's (windows whose sets all agree; the first kernel variant's
options, one more compile). A variant that fails records the first line of its error and the run goes
on.

Writes ``DIR/micro-gpu.json`` (the command, device, JAX version, date and the rows), again after every
variant, so that a run stopped early leaves what it measured.
"""

import os

os.environ["JAX_DEFAULT_MATMUL_PRECISION"] = "highest"  # XLA's products in float32, as the kernel's

import argparse  # noqa: E402
import datetime  # noqa: E402
import json  # noqa: E402
import statistics  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.dirname(HERE))))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import kernel as K  # noqa: E402
from xsys_jax.predictor import informer  # noqa: E402
from xsys_jax.trajectories import human  # noqa: E402

CHECKPOINT = os.path.join(os.path.dirname(informer.__file__), "..", "data", "predictor.npz")
F32_FLOPS = 67e12


def windows(cfg, n: int) -> np.ndarray:
    """``[n, W_p, I]`` windows (rad) at evenly spaced starts over all participants' recordings."""
    qs = [np.asarray(human.participant_trajectory(p).q[:, : cfg.num_joints]) for p in human.participants()]
    total = sum(len(q) - cfg.w_p + 1 for q in qs)
    stride = max(1, total // n)
    cut = [q[s: s + cfg.w_p] for q in qs for s in range(0, len(q) - cfg.w_p + 1, stride)]
    return np.stack(cut[:n]).astype(np.float32)


def network_inputs(cfg, norm, x):
    """The tokens ``[N, W_p / s, I]`` and expert tokens ``[N, H / s, I K]`` ``informer.apply`` feeds the
    network (the latter None without the "mixture" head)."""
    mean, std = norm.mean[None, None, :], norm.std[None, None, :]
    tokens = informer.decimate((x - mean) / std, cfg.token_slots)
    if cfg.baseline != "mixture":
        return tokens, None
    ex = informer.experts(cfg, x)
    rel = (ex - x[..., -1:, :, None]) / std[..., None]
    return tokens, informer.decimate(rel.reshape(rel.shape[:-2] + (-1,)), cfg.token_slots)


def first_line(e: BaseException) -> str:
    text = f"{type(e).__name__}: {e}"
    return next((line for line in text.splitlines() if line.strip()), text)[:500]


def main(argv) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", required=True)
    ap.add_argument("--sizes", type=int, nargs="+", default=[800, 4096])
    ap.add_argument("--calls", type=int, default=20)
    ap.add_argument("--variants", nargs="+",
                    default=["xla", "xla-tf32", "kernel-w8-s-tf32", "kernel-w4-s-tf32", "kernel-w8-s-bf16"])
    ap.add_argument("--no-queries", action="store_true", help="skip the selected queries' check")
    args = ap.parse_args(argv)
    os.makedirs(args.out, exist_ok=True)
    params, cfg, norm, _ = informer.load(CHECKPOINT)
    model_flops = None
    try:
        sys.path.insert(0, HERE)
        from lower import dot_flops
        one = jnp.zeros((1, cfg.input_tokens, cfg.num_joints), jnp.float32)
        one_ex = jnp.zeros((1, cfg.output_tokens, cfg.num_joints * len(informer.EXPERTS)), jnp.float32)
        model_flops = dot_flops(jax.make_jaxpr(lambda p, t, e: informer.forward_tokens(p, cfg, t, e))(params, one, one_ex).jaxpr)
    except Exception as e:  # noqa: BLE001 (the count is a side note)
        print("FLOP count failed:", first_line(e))

    def options(name):
        """``kernel-w8[-r32][-s][-tf32|-bf16][-params]`` -> (keywords of ``kernel.forward_tokens``, padded
        in the call)."""
        parts = name.split("-")
        kw = dict(num_warps=int(next(p[1:] for p in parts if p.startswith("w"))),
                  block_rows=int(next((p[1:] for p in parts if p.startswith("r")), K.ROWS)),
                  stages="s" in parts, products=next((p for p in parts if p in K.PRODUCTS), "float32"))
        return kw, parts[-1] == "params"

    prepared = {}

    def variant(name):
        """``(jitted f(first, tokens, expert_tokens), first)``: ``first`` the params or prepared weights."""
        if name == "xla-bf16-net":  # parameters, tokens and activations in bfloat16, as tests/test_informer.py runs it
            low = jax.tree.map(lambda a: a.astype(jnp.bfloat16), params)

            def xla_low(p, t, e):
                return informer.forward_tokens(p, cfg, t.astype(jnp.bfloat16), e.astype(jnp.bfloat16)).astype(jnp.float32)

            return jax.jit(xla_low), low
        if name.startswith("xla"):
            precision = {"xla": "highest", "xla-tf32": "tensorfloat32", "xla-bf16": "bfloat16"}[name]

            def xla(p, t, e):
                with jax.default_matmul_precision(precision):
                    return informer.forward_tokens(p, cfg, t, e)

            return jax.jit(xla), params
        kw, in_call = options(name)
        if in_call:
            return jax.jit(lambda p, t, e: K.forward_tokens(p, cfg, t, e, **kw)), params
        rows = kw["block_rows"]
        if rows not in prepared:
            prepared[rows] = jax.jit(K.prepare, static_argnums=(1, 2))(params, cfg, rows)
        return jax.jit(lambda w, t, e: K.forward_tokens(None, cfg, t, e, weights=w, **kw)), prepared[rows]

    names = args.variants
    rows, checks = [], []
    device = jax.devices()[0]
    print(f"{device.device_kind}, JAX {jax.__version__}", flush=True)

    def save():
        result = dict(
            command="python results/bench/informer-kernel/micro_gpu.py " + " ".join(argv),
            device=f"{device.platform} ({device.device_kind})", jax_version=jax.__version__,
            date=datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
            model=dict(checkpoint="xsys_jax/data/predictor.npz", config=str(cfg)),
            product_flops_per_window=model_flops,
            float32_floor_ms={str(n): model_flops * n / F32_FLOPS * 1e3 for n in args.sizes} if model_flops else None,
            rows=[{k: v for k, v in r.items() if k != "out"} for r in rows], query_sets=checks)
        path = os.path.join(args.out, "micro-gpu.json")
        with open(path, "w") as f:
            json.dump(result, f, indent=1)
        return path

    for n in args.sizes:
        x = jnp.asarray(windows(cfg, n))
        tokens, ex_tokens = jax.jit(lambda x: network_inputs(cfg, norm, x))(x)
        compiled, size_rows, call_args = {}, {}, {}
        for name in names:
            row = dict(variant=name, windows=n)
            size_rows[name] = row
            rows.append(row)
            try:
                f, first = variant(name)
                call_args[name] = (first, tokens, ex_tokens)
                t0 = time.perf_counter()
                compiled[name] = f.lower(*call_args[name]).compile()
                row["compile_s"] = time.perf_counter() - t0
                for _ in range(2):
                    out = jax.block_until_ready(compiled[name](*call_args[name]))
                row["out"] = out
                print(f"{name} N={n}: compiled in {row['compile_s']:.1f} s", flush=True)
            except Exception as e:  # noqa: BLE001 (a variant that fails is recorded, the others run)
                row["error"] = first_line(e)
                compiled.pop(name, None)
                print(f"{name} N={n}: {row['error']}", flush=True)
            save()
        times = {name: [] for name in compiled}
        for _ in range(args.calls):
            for name, f in compiled.items():
                t0 = time.perf_counter()
                jax.block_until_ready(f(*call_args[name]))
                times[name].append(time.perf_counter() - t0)
        ref = size_rows.get("xla", {}).get("out")
        for name, row in size_rows.items():
            out = row.pop("out", None)
            if name in times:
                row["median_ms"] = 1e3 * statistics.median(times[name])
                row["times_ms"] = [1e3 * t for t in times[name]]
                row["us_per_window"] = 1e3 * row["median_ms"] / n
            if out is not None and ref is not None and name != "xla":  # against float32 XLA
                row["max_abs_difference"] = float(jnp.max(jnp.abs(out - ref)))
                row["max_abs_xla"] = float(jnp.max(jnp.abs(ref)))
            print(json.dumps({k: v for k, v in row.items() if k != "times_ms"}), flush=True)
        save()
        kernels = [v for v in names if not v.startswith("xla")]
        if args.no_queries or checks or not kernels:
            continue
        try:  # the selected queries, kernel against XLA
            kw, _ = options(kernels[0])
            out, kernel_tops = jax.jit(lambda p, t, e: K.forward_tokens_and_tops(p, cfg, t, e, **kw))(
                params, tokens, ex_tokens)
            same = np.asarray(K.same_tops(kernel_tops, jax.jit(lambda p, t: K.xla_tops(p, cfg, t))(params, tokens)))
            check = dict(windows=n, variant=kernels[0], same_query_sets=int(same.sum()))
            if ref is not None:
                diff = np.max(np.abs(np.asarray(out) - np.asarray(ref)), axis=(1, 2))
                check["max_abs_difference_where_same"] = float(diff[same].max()) if same.any() else None
                check["max_abs_difference_where_not"] = float(diff[~same].max()) if (~same).any() else None
        except Exception as e:  # noqa: BLE001
            check = dict(windows=n, error=first_line(e))
        checks.append(check)
        print(json.dumps(check), flush=True)
        save()
    print("wrote", save())
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
