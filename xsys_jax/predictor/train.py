"""Train and evaluate the attention predictor (docs/design.md section 7): ``python -m xsys_jax train-predictor``.

1. Data: windows reconstructed by this project's own scheduling, channel and reconstruction
   (:mod:`xsys_jax.predictor.data`) under a spread of packet rates, on synthetic teleoperation trajectories and on
   the real human-arm recordings; held out by trajectory (synthetic: other keys) and by participant.
2. Training: jitted epochs (``lax.scan`` over minibatches) of Adam with gradient clipping on the
   normalised MSE (eq. 3); a progress bar; one ``/train`` message per epoch in the run's MCAP.
3. A checkpoint (one ``.npz``: parameters, model config, normaliser, how it was made).
4. Evaluation on the held-out sets at several packet rates: MSE and mean end-effector error against the
   horizon for the model, hold, linear and constant-acceleration extrapolation (``/eval`` messages), then
   the table and the figure, drawn from the MCAP.
"""

from __future__ import annotations

import dataclasses
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from xsys_jax.predictor import data as D, evaluate as E, informer
from xsys_jax import logs, nn, optim
from xsys_jax.system import prediction
from xsys_jax.config import Config, to_dict
from xsys_jax.progress import Progress
from xsys_jax.trajectories import human, synthetic

__all__ = ["TrainSettings", "SCALES", "make_data", "train", "evaluate"]



@dataclasses.dataclass(frozen=True)
class TrainSettings:
    """How much data and training. Attributes: data_seconds (episode length of the data, s); synthetic
    and human train / test episodes; synthetic_val (synthetic episodes of their own, neither trained on
    nor reported, whose windows under the evaluation schedules pick the epoch kept); stride (slots
    between windows); epochs; batch; lr (the peak learning rate); lr_decay (a linear warm-up over the
    first 5 % of the updates, then a half cosine to 0.1 lr at the last epoch; False: lr throughout);
    fit_prior (the "mixture" head's per-horizon blend of hold, linear and constant acceleration fitted
    to 1024 training windows before training, :func:`informer.fit_mixture_prior`); max_grad_norm;
    weight_by_linear (weight each horizon's loss term by 1 / linear extrapolation's RMS error there on
    the training windows, mean 1: the loss then asks to beat linear by the same factor at every
    horizon instead of being dominated by the longest); weight_power (the weights are 1 / RMS^power:
    1 weights each horizon's squared error by 1 / RMS, so a horizon's pull still grows with its RMS;
    2 by 1 / MSE, each horizon's term is its MSE relative to linear's); window_power (each window's
    terms weighted by its own linear-extrapolation RMS error^-power, mean 1 over the batch; 2: each
    window's term is its error relative to linear's. Without it the windows of stale data, whose errors
    are up to 10^4 times larger, decide the loss and the model learns to hedge towards hold on fresh
    windows too); model (InformerConfig field
    overrides; the default is the shipped checkpoint's network: the mixture head without offsets on 40
    tokens of 50 slots, one ProbSparse encoder layer and one decoder layer of width 32, 2 heads)."""

    data_seconds: float = 20.0
    synthetic_train: int = 8
    human_train: int = 8
    synthetic_test: int = 3
    human_test: int = 3
    synthetic_val: int = 2
    stride: int = 500
    epochs: int = 12
    batch: int = 64
    lr: float = 3e-4
    lr_decay: bool = True
    fit_prior: bool = True
    max_grad_norm: float = 1.0
    weight_by_linear: bool = True
    weight_power: float = 1.0
    window_power: float = 2.0
    model: tuple = (("baseline", "mixture"), ("offset_ramp_slots", 100), ("mixture_offsets", False),
                    ("token_slots", 50), ("label_tokens", 4), ("d_model", 32), ("num_heads", 2), ("d_ff", 64),
                    ("encoder_layers", 1))


SCALES = {
    "cpu": TrainSettings(),
    "cpu-large": TrainSettings(synthetic_train=24, human_train=24, stride=250),
    "tiny": TrainSettings(data_seconds=4.0, synthetic_train=2, human_train=1, synthetic_test=1, human_test=1,
                          stride=400, epochs=2, batch=16),
    "paper": TrainSettings(data_seconds=50.0, synthetic_train=64, human_train=48, synthetic_test=8, human_test=8,
                           stride=250, epochs=40, batch=256),
}

EVAL_SCHEDULES = (D.SCHEDULES[0], D.SCHEDULES[2], D.SCHEDULES[5], D.SCHEDULES[7])


def _human_q(ids, num_slots: int, count: int, key) -> jax.Array:
    pool = human.human_episodes(num_slots, participants=ids, stride=num_slots // 2)
    pick = np.asarray(jax.random.choice(key, pool.q.shape[0], (min(count, pool.q.shape[0]),), replace=False))
    return pool.q[np.sort(pick)]


def make_data(cfg: Config, s: TrainSettings, key: jax.Array, schedules=D.SCHEDULES):
    """Train windows, the held-out sets and the validation windows: ``(train Windows, {name: [(schedule,
    params, Windows)]}, info, validation Windows)``; the validation windows come from synthetic episodes
    of their own under the evaluation schedules."""
    sysc = cfg.system
    n = int(round(s.data_seconds * 1000.0 / sysc.slot_ms))
    if n <= sysc.w_l + sysc.h:
        raise ValueError(f"data episodes of {n} slots are too short for W_l + H = {sysc.w_l + sysc.h}")
    k_syn_train, k_syn_test, k_hum_train, k_hum_test, k_data = jax.random.split(key, 5)
    k_syn_val = jax.random.fold_in(key, 7)
    train_ids, test_ids = human.split_participants(0.25, seed=cfg.seed)
    syn_train = synthetic.generate_batch(k_syn_train, s.synthetic_train, n, cfg.trajectory.synthetic, sysc.num_joints).q
    syn_test = synthetic.generate_batch(k_syn_test, s.synthetic_test, n, cfg.trajectory.synthetic, sysc.num_joints).q
    sources_train = [syn_train]
    if s.human_train > 0:
        sources_train.append(_human_q(train_ids, n, s.human_train, k_hum_train))
    parts = [D.build_dataset(sysc, jax.random.fold_in(k_data, i), q, s.stride, schedules)
             for i, q in enumerate(sources_train)]
    train = D.Windows(*(jnp.concatenate(f) for f in zip(*parts)))
    tests = {"synthetic (held-out trajectories)": syn_test}
    if s.human_test > 0:
        tests[f"human (held-out participants {', '.join(test_ids)})"] = _human_q(test_ids, n, s.human_test, k_hum_test)
    held_out = {}
    for name, q in tests.items():
        held_out[name] = [(sched, params, D.build_dataset(sysc, jax.random.fold_in(k_data, 99), q, s.stride,
                                                          [(sched, params)]))
                          for sched, params in EVAL_SCHEDULES]
    syn_val = synthetic.generate_batch(k_syn_val, max(1, s.synthetic_val), n, cfg.trajectory.synthetic, sysc.num_joints).q
    val = D.build_dataset(sysc, jax.random.fold_in(k_data, 98), syn_val, s.stride, EVAL_SCHEDULES)
    info = dict(train_ids=train_ids, test_ids=test_ids, train_windows=int(train.x.shape[0]),
                val_windows=int(val.x.shape[0]))
    return train, held_out, info, val


def model_config(cfg: Config, s: TrainSettings) -> informer.InformerConfig:
    return informer.InformerConfig(w_p=cfg.system.w_p, h=cfg.system.h, num_joints=cfg.system.num_joints,
                                   **dict(s.model))


def train(cfg: Config, s: TrainSettings, out: Path, command: str, checkpoint: Path | None = None,
          time_limit_s: float | None = None):
    """The whole job: data, training, checkpoint, evaluation. Returns the checkpoint path.

    The checkpoint is rewritten whenever the held-out loss improves, so a job killed midway leaves its
    best model so far; with ``time_limit_s``, training stops after the epoch that passes that many
    seconds and goes on to the evaluation."""
    out.mkdir(parents=True, exist_ok=True)
    key = jax.random.key(cfg.seed)
    key_data, key_init, key_epochs = jax.random.split(key, 3)
    t0 = time.perf_counter()
    train_set, held_out, data_info, val = make_data(cfg, s, key_data)
    mcfg = model_config(cfg, s)
    norm = informer.fit_normaliser(train_set.x)
    params = informer.init(key_init, mcfg)
    steps = s.epochs * (int(train_set.x.shape[0]) // s.batch)
    lr = optim.warmup_cosine_schedule(s.lr, steps, steps // 20, 0.1) if s.lr_decay and steps > 1 else s.lr
    opt = optim.adam_with_clipping(lr, s.max_grad_norm)
    opt_state = opt.init(params)
    weights = horizon_weights(train_set, norm, mcfg, s.weight_power) if s.weight_by_linear else None
    if s.fit_prior and mcfg.baseline == "mixture":
        sub = np.sort(np.asarray(jax.random.permutation(jax.random.fold_in(key_init, 1), train_set.x.shape[0])[:1024]))
        fit = jax.jit(lambda p, x, y: informer.fit_mixture_prior(p, mcfg, norm, x, y, weights, s.window_power))
        params = fit(params, train_set.x[sub], train_set.y[sub])
    epoch = jax.jit(informer.make_epoch(mcfg, norm, opt, s.batch, weights, s.window_power))
    pick = np.sort(np.asarray(jax.random.permutation(jax.random.fold_in(key_data, 3), val.x.shape[0])[:1024]))
    val_x, val_y = val.x[pick], val.y[pick]  # at most 1024 validation windows, all schedules
    val_loss = jax.jit(lambda p: informer.loss(p, mcfg, norm, val_x, val_y)[1])
    data = informer.Batch(train_set.x, train_set.y)
    print(f"train-predictor: {data_info['train_windows']} training windows "
          f"({time.perf_counter() - t0:.1f} s to make), {nn.count_params(params)} parameters, "
          f"{s.epochs} epochs of batch {s.batch}, JAX on {jax.default_backend()}")
    log_path = out / "train_predictor.mcap"
    ckpt = checkpoint or (out / "predictor.npz")

    def meta(kept: dict, last: dict) -> dict:
        return dict(command=command, trained=time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime()),
                    device=str(jax.devices()[0]), data=data_info, settings=dataclasses.asdict(s),
                    kept_epoch=kept, last_epoch=last)

    best = None
    with logs.RunWriter(log_path, config=dict(system=to_dict(cfg), settings=dataclasses.asdict(s),
                                              model=dataclasses.asdict(mcfg), data=data_info)) as log, \
            Progress(s.epochs, "training", unit="epoch") as bar:
        log.write("/run", dict(command=command, device=str(jax.devices()[0].device_kind),
                               platform=jax.default_backend(),
                               date=time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime())))
        for e in range(s.epochs):
            t1 = time.perf_counter()
            params, opt_state, metrics = epoch(params, opt_state, data, jax.random.fold_in(key_epochs, e))
            v = jax.device_get(val_loss(params))
            m = jax.device_get(metrics)
            msg = dict(epoch=e + 1, loss=float(np.mean(m["loss"])), mse_rad2=float(np.mean(m["mse_rad2"])),
                       hold_mse_rad2=float(np.mean(m["hold_mse_rad2"])), val_mse_rad2=float(v["mse_rad2"]),
                       val_hold_mse_rad2=float(v["hold_mse_rad2"]), seconds=time.perf_counter() - t1)
            log.write("/train", msg)
            log.flush()
            if best is None or msg["val_mse_rad2"] < best[0]["val_mse_rad2"]:
                best = (msg, params)  # early stopping: keep the epoch with the lowest validation mse
                informer.save(ckpt, params, mcfg, norm, meta(msg, msg))
            bar.update(1, loss=msg["loss"], val_mse=msg["val_mse_rad2"], hold=msg["val_hold_mse_rad2"])
            if time_limit_s is not None and e + 1 < s.epochs and time.perf_counter() - t0 > time_limit_s:
                print(f"train-predictor: time limit of {time_limit_s:g} s reached after epoch {e + 1} of {s.epochs}",
                      file=sys.stderr)
                break
        best_msg, params = best
        informer.save(ckpt, params, mcfg, norm, meta(best_msg, msg))
        log.write("/checkpoint", dict(path=str(ckpt), kept_epoch=best_msg["epoch"],
                                      val_mse_rad2=best_msg["val_mse_rad2"], parameters=nn.count_params(params)))
        evaluate(params, mcfg, norm, held_out, log, cfg.system.slot_ms)
    report(log_path, out)
    return ckpt


def horizon_weights(data: D.Windows, norm: informer.Normaliser, mcfg: informer.InformerConfig,
                    power: float = 1.0) -> jax.Array:
    """``[H]``: 1 / RMS^power of linear extrapolation's error (normalised units) at each horizon on
    ``data``, scaled to mean 1."""
    lin = E.forecast_all(lambda w: prediction.window_linear(w, mcfg.h), data.x)
    rms = jnp.sqrt(jnp.mean(jnp.square((lin - data.y) / norm.std[None, None, :]), axis=(0, 2)))
    w = 1.0 / jnp.maximum(rms, 1e-6) ** power
    return w / jnp.mean(w)


def evaluate(params, mcfg, norm, held_out, log: logs.RunWriter, slot_ms: float) -> None:
    """``/eval`` messages: per held-out set, schedule and forecaster, the errors by horizon."""
    forecasters = dict(E.CLASSICAL(mcfg.h))
    forecasters["attention"] = lambda w: informer.apply(params, mcfg, norm, w)
    for set_name, per_schedule in held_out.items():
        for sched, sp, win in per_schedule:
            rate = float(jnp.mean(win.rate_hz))
            for name, fn in forecasters.items():
                pred = E.forecast_all(fn, win.x, batch=128)
                err = E.errors_by_horizon(pred, win.y, slot_ms=slot_ms)
                log.write("/eval", dict(set=set_name, schedule=sched, schedule_params=[float(v) for v in sp],
                                        packet_rate_hz=rate, forecaster=name, windows=int(win.x.shape[0]),
                                        horizon_ms=err["horizon_ms"].tolist(), mse_rad2=err["mse"].tolist(),
                                        ee_error_m=err["ee_error_m"].tolist()))
        log.flush()


def report(log_path: Path, out: Path) -> None:
    """Table and figure of a train-predictor run, from its MCAP."""
    run = logs.read_run(log_path)
    evals = run.messages.get("/eval", [])
    kept = run.messages.get("/checkpoint", [{}])[0]
    made = run.messages.get("/run", [{}])[0]
    lines = [f"Made by `{made.get('command', '?')}` on {made.get('platform', '?')} ({made.get('device', '?')}), "
             f"{made.get('date', '?')}.", "",f"Predictor evaluation from `{log_path.name}` ({run.config.get('data', {}).get('train_windows')} "
             f"training windows; checkpoint from epoch {kept.get('epoch', kept.get('kept_epoch'))}, "
             f"{kept.get('parameters')} parameters). MSE in rad^2 (mean over joints) / mean flange position "
             f"error in mm, by horizon; lower is better; bold: the best forecaster at that horizon.", ""]
    for set_name in dict.fromkeys(m["set"] for m in evals):
        for sched in dict.fromkeys(_label(m) for m in evals if m["set"] == set_name):
            rows = [m for m in evals if m["set"] == set_name and _label(m) == sched]
            hs = rows[0]["horizon_ms"]
            lines.append(f"**{set_name}**, schedule {sched} ({rows[0]['packet_rate_hz']:.0f} packets/s, "
                         f"{rows[0]['windows']} windows)")
            lines.append("")
            lines.append("| forecaster | " + " | ".join(f"{h} ms" for h in hs) + " |")
            lines.append("|---|" + "---|" * len(hs))
            best_mse = np.min([r["mse_rad2"] for r in rows], axis=0)
            for r in rows:
                cells = []
                for k in range(len(hs)):
                    c = f"{r['mse_rad2'][k]:.2e} / {1000 * r['ee_error_m'][k]:.1f}"
                    cells.append(f"**{c}**" if r["mse_rad2"][k] == best_mse[k] else c)
                lines.append(f"| {r['forecaster']} | " + " | ".join(cells) + " |")
            lines.append("")
    (out / "predictor_eval.md").write_text("\n".join(lines) + "\n")
    try:
        _figure(run, out / "predictor_eval.png")
    except ImportError as e:  # a machine without matplotlib: the MCAP log is there to plot later
        print(f"(no figure: {e})", file=sys.stderr)


def _label(m: dict) -> str:
    """A schedule's name with its parameters (horizon dropped), e.g. ``periodic(20)``."""
    return f"{m['schedule']}({', '.join(f'{float(v):.3g}' for v in m['schedule_params'][1:])})"


def _figure(run: logs.Run, path: Path) -> None:
    from xsys_jax.plotting import _pyplot

    plt = _pyplot()
    evals = run.messages.get("/eval", [])
    sets = list(dict.fromkeys(m["set"] for m in evals))
    scheds = list(dict.fromkeys(_label(m) for m in evals))
    train = run.table("/train")
    fig, axes = plt.subplots(len(sets) + 1, len(scheds), figsize=(4.2 * len(scheds), 3.4 * (len(sets) + 1)),
                             constrained_layout=True, squeeze=False)
    for i, set_name in enumerate(sets):
        for j, sched in enumerate(scheds):
            ax = axes[i, j]
            for m in (m for m in evals if m["set"] == set_name and _label(m) == sched):
                ax.plot(m["horizon_ms"], np.asarray(m["ee_error_m"]) * 1000, marker="o", ms=3,
                        lw=2.2 if m["forecaster"] == "attention" else 1.2, label=m["forecaster"])
                rate = m["packet_rate_hz"]
            ax.set(title=f"{set_name.split(' (')[0]}, {sched}\n{rate:.0f} packets/s", xlabel="horizon (ms)",
                   ylabel="mean EE error (mm)", yscale="log")
            ax.grid(alpha=0.3, which="both")
            if i == 0 and j == 0:
                ax.legend(fontsize=8)
    ax = axes[-1, 0]
    if "epoch" in train:
        ax.plot(train["epoch"], train["mse_rad2"], label="train mse")
        ax.plot(train["epoch"], train["val_mse_rad2"], label="validation mse")
        ax.plot(train["epoch"], train["val_hold_mse_rad2"], ls="--", label="validation hold")
        ax.set(xlabel="epoch", ylabel="mse (rad$^2$)", yscale="log", title="training")
        ax.legend(fontsize=8)
        ax.grid(alpha=0.3)
    for ax in axes[-1, 1:]:
        ax.axis("off")
    fig.savefig(path, dpi=100)
    plt.close(fig)


def main(args, cfg: Config) -> int:
    s = SCALES[args.scale]
    if args.epochs is not None:
        s = dataclasses.replace(s, epochs=args.epochs)
    if getattr(args, "window_power", None) is not None:
        if not args.window_power >= 0:
            print(f"error: --window-power must be 0 or more, got {args.window_power}", file=sys.stderr)
            return 2
        s = dataclasses.replace(s, window_power=args.window_power)
    if getattr(args, "lr", None) is not None:
        if not args.lr > 0:
            print(f"error: --lr must be positive, got {args.lr}", file=sys.stderr)
            return 2
        s = dataclasses.replace(s, lr=args.lr)
    if getattr(args, "weight_power", None) is not None:
        s = dataclasses.replace(s, weight_power=args.weight_power)
    out = Path(args.out)
    command = "python -m xsys_jax train-predictor " + " ".join(sys.argv[2:] if len(sys.argv) > 2 else [])
    ckpt = Path(args.checkpoint) if args.checkpoint else None
    path = train(cfg, s, out, command.strip(), ckpt, getattr(args, "time_limit", None))
    print(f"wrote {path}\nwrote {out / 'train_predictor.mcap'}\nwrote {out / 'predictor_eval.md'}\n"
          f"wrote {out / 'predictor_eval.png'}")
    return 0
