"""Run from the repository root: python results/scheduler-cpu-pose/integral_trigger.py LAMBDA [BETA,BETA,...]
(0.99 and 0,0.5,1,2,4; then 0.99 0,-0.25,-0.5 and 0.9 0,0.5,1)

Headroom check: the pose trigger with a threshold lowered by the recent pose error, threshold - beta * m,
m the leaky mean (decay lambda per slot, restarted at each send) of the first-order pose-error estimate
since the last packet, floored at a quarter of the threshold; on the scheduler CPU protocol's evaluation
episodes (8 seeds x 8 episodes of 10 s). beta = 0 is the pose trigger."""
import sys
from pathlib import Path
sys.path.insert(0, str(Path(__file__).resolve().parent))
from typing import NamedTuple
import jax, jax.numpy as jnp
from speed_trigger import N, S, compare  # the harness; AP's alpha is beta here and its vref lambda

class St(NamedTuple):
    sent: S._Sent
    m: jax.Array

def integral_pose_trigger():
    def init(params, q0):
        return St(S._sent_init(params, q0, N), jnp.zeros((), q0.dtype))
    def act(params, st, obs, key):
        q = obs.q[:N]
        d = q - S._sent_guess(st.sent, obs.t)
        share = S.pose_weights(obs.jac, N, params.omega_pos, params.omega_rot) * jnp.abs(d)
        e = S.pose_error_estimate(obs.jac, d, params.omega_pos, params.omega_rot)
        m = params.vref * st.m + (1 - params.vref) * e
        thr = jnp.maximum(params.threshold - params.alpha * m, 0.25 * params.threshold)
        send = (e >= thr) & (share >= S.POSE_TRIGGER_SHARE * thr)
        m = jnp.where(send.any(), 0.0, m)
        return S.Action(send, jnp.full((N,), params.horizon, jnp.int32)), St(S._sent_advance(st.sent, send, obs.t, q), m)
    return S.Scheduler("integral_pose_trigger", init, act)

if __name__ == "__main__":
    compare(integral_pose_trigger(), float(sys.argv[1]) if len(sys.argv) > 1 else 0.99,
            [float(a) for a in sys.argv[2].split(",")] if len(sys.argv) > 2 else [0.0, 0.5, 1.0, 2.0, 4.0], "beta")
