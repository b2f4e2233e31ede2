"""ProbSparse or full attention: which is faster at this project's lengths (docs/design.md section 7)?

    python experiments/attention_speed.py                      # writes results/bench/attention-cpu.json
    python experiments/attention_speed.py --token-slots 10 5 --repeats 20 --batch 64

Times the jitted forward pass :func:`xsys_jax.predictor.informer.apply` (window ``[B, 2000, 5]`` -> forecast
``[B, 500, 5]``) of the default :class:`~xsys_jax.predictor.informer.InformerConfig` with ``attention="full"``
and ``attention="probsparse"`` (M measured on ``c ceil(ln L)`` sampled keys, the paper's method; and,
for short sequences, on all keys, the exact variant), each the median of ``--repeats`` calls after one
compiling warm-up call, with ``block_until_ready``. Same params, same input for every variant (the
params do not depend on the attention mode).

Beside the default decimation (10 slots per token, 200 encoder tokens) it times a finer one
(``--token-slots``, default 2: 1000 encoder tokens), with ``label_tokens`` scaled to cover the same
200 slots. The un-decimated model (1 slot per token, 2000 tokens) does not fit the time budget on a
2-core CPU: one full-attention forward pass at batch 64 took 33 s (9 GB peak memory) in a one-off
trial, so 20 timed calls would take over 11 minutes.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import json
import os
import platform
import statistics
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from xsys_jax.errors import ArgumentParser  # noqa: E402
from xsys_jax.predictor import informer as inf  # noqa: E402
from xsys_jax import nn  # noqa: E402


def device_name() -> str:
    d = jax.devices()[0]
    if d.platform == "cpu":
        return f"cpu ({platform.processor() or platform.machine()}, {os.cpu_count()} cores)"
    return f"{d.platform} ({getattr(d, 'device_kind', d.platform)})"


def timed(fn, *args, repeats: int) -> tuple[float, float, list[float]]:
    """``(first_call_s, median_s, all_s)``: one compiling call, then ``repeats`` timed calls."""
    t0 = time.perf_counter()
    jax.block_until_ready(fn(*args))
    first = time.perf_counter() - t0
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t0)
    return first, statistics.median(times), times


def variants(token_slots: int, exact_max_tokens: int):
    base = inf.InformerConfig()
    label = base.label_tokens * base.token_slots // token_slots  # the same 200 slots of label
    cfg = inf.InformerConfig(token_slots=token_slots, label_tokens=label, attention="full")
    yield "full", cfg
    yield "probsparse (sampled M)", dataclasses.replace(cfg, attention="probsparse", probsparse_sampled=True)
    if cfg.input_tokens <= exact_max_tokens:
        yield "probsparse (exact M)", dataclasses.replace(
            cfg, attention="probsparse", probsparse_sampled=False)


def main(argv=None) -> int:
    """The command; a user error is one line on stderr and exit code 2 (:func:`xsys_jax.errors.run`)."""
    from xsys_jax import errors

    return errors.run(_main, argv)


def _main(argv=None) -> int:
    parser = ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", default="results/bench", help="output folder (default results/bench)")
    parser.add_argument("--token-slots", type=int, nargs="+", default=[10, 2])
    parser.add_argument("--batch", type=int, default=64)
    parser.add_argument("--repeats", type=int, default=20)
    parser.add_argument("--exact-max-tokens", type=int, default=200,
                        help="time the exact-M ProbSparse only up to this many encoder tokens")
    args = parser.parse_args(argv)
    command = " ".join(["python", "experiments/attention_speed.py"] + (argv if argv is not None else sys.argv[1:]))

    load_before = os.getloadavg()
    key_params, key_x = jax.random.split(jax.random.PRNGKey(0))
    rows = []
    for s in args.token_slots:
        medians = {}
        for name, cfg in variants(s, args.exact_max_tokens):
            params = inf.init(key_params, cfg)
            # A random walk of joint angles (rad), and its normaliser: realistic magnitudes.
            x = jnp.cumsum(0.01 * jax.random.normal(key_x, (args.batch, cfg.w_p, cfg.num_joints)), axis=1)
            norm = inf.fit_normaliser(x)
            fn = jax.jit(lambda p, n, w, cfg=cfg: inf.apply(p, cfg, n, w))
            first, median, times = timed(fn, params, norm, x, repeats=args.repeats)
            medians[name] = median
            n_top = [inf.probsparse_sizes(L, cfg.probsparse_factor, cfg.probsparse_sampled)
                     for L in cfg.encoder_lengths] if cfg.attention == "probsparse" else None
            row = dict(
                attention=name, token_slots=s, batch=args.batch, w_p=cfg.w_p, h=cfg.h,
                encoder_lengths=list(cfg.encoder_lengths), decoder_tokens=cfg.decoder_tokens,
                probsparse_u_U_per_layer=n_top, params=nn.count_params(params),
                seconds_median=median, seconds_min=min(times), seconds_max=max(times), first_call_s=first,
                windows_per_s=args.batch / median,
            )
            rows.append(row)
            print(f"token_slots={s:3d} {name:24s} median {1e3 * median:9.2f} ms  "
                  f"(first call {first:.2f} s)", flush=True)
        for row in rows:
            if row["token_slots"] == s:
                row["ratio_full_over_this"] = medians["full"] / row["seconds_median"]

    default = [r for r in rows if r["token_slots"] == inf.InformerConfig().token_slots]
    fastest = min(default, key=lambda r: r["seconds_median"])["attention"] if default else None
    result = dict(
        benchmark="attention",
        command=command,
        device=device_name(),
        jax_version=jax.__version__,
        date=datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        precision="float32",
        matmul_precision=jax.config.jax_default_matmul_precision,
        repeats=args.repeats,
        timed="jit(informer.apply) forward, [B, 2000, 5] -> [B, 500, 5], median of repeats after one "
              "compiling call, block_until_ready",
        ratio_definition="ratio_full_over_this = median(full) / median(this variant); > 1: faster than full",
        fastest_at_default_token_slots=fastest,
        load_average_1_5_15min=dict(before=list(load_before), after=list(os.getloadavg())),
        notes="token_slots=1 (2000 tokens, un-decimated) is not timed: one full-attention forward at "
              "batch 64 took 33 s and 9 GB in a one-off trial on this CPU; token_slots=2 (1000 tokens) "
              "stands in for it. ProbSparse applies to the encoder self-attention only; decoder self- "
              "and cross-attention are full in every variant.",
        rows=rows,
    )
    out_dir = Path(args.out)
    out_dir.mkdir(parents=True, exist_ok=True)
    platform_tag = "gpu" if jax.default_backend() == "gpu" else "cpu"
    path = out_dir / f"attention-{platform_tag}.json"
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(result, indent=2) + "\n")
    tmp.replace(path)
    print(f"wrote {path}", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
