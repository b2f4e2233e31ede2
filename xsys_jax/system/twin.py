"""The digital twin at the server: PD control (paper eq. 4) and 60 Hz rendering (eq. 5).

Control (docs/pipeline.md steps 5 and 8). Every ``N_c`` slots the twin's acceleration is set to
``u = kp (theta* - theta) + kd (omega* - omega)`` (1/s^2 times rad, 1/s times rad/s) and held; every slot
the joint-space double integrator advances exactly under it, ``theta += omega dt + u dt^2 / 2``,
``omega += u dt``. Over a control period ``T_c`` with a fixed target this is ``x_{k+1} = A x_k`` on
``x = (theta - theta*, omega)`` (:func:`closed_loop`).

The twin model is a plug-in, as the predictor and the scheduler are: a :class:`Twin` is a name and three
pure functions over its own state, which may be any pytree with a field ``theta [I]`` (the scheduled
joints' angles, rad: what the pipeline renders and traces):

* ``init(q0 [7], num_joints) -> state``: at rest at the initial pose;
* ``control(state, target [I], target_velocity [I], q [7], kp, kd, slot_s) -> state``: a control slot
  sets the held input from the target (rad), its velocity (rad/s), the real arm's angles ``q`` (for the
  unscheduled joints), the gains and the slot length (s);
* ``advance(state, slot_s) -> state``: one slot of motion under the held input.

:func:`double_integrator` (config ``system.twin_model = "double_integrator"``, the paper's and
docs/pipeline.md's twin) and :func:`rigid_body` (``"mjx"``) are the two; :func:`get` maps the config's
name to one. Their functions are module-level, so two calls of one factory give equal plug-ins (a
:class:`~xsys_jax.system.pipeline.Pipeline`, a static argument of compiled programs, is compared by them).

Rendering (step 6). Refresh ``k`` is at slot ``ceil(k * 1000 / (render_hz * slot_ms))``, computed with
exact fractions (1000 / 60 is not an integer); a captured frame is displayed ``L`` refreshes later. A frame
is the configuration rendered (the twin's angles, the real arm's for the unscheduled joints); its pose is
computed after the slot scan, for all slots at once.
"""

from __future__ import annotations

import functools
from fractions import Fraction
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from xsys_jax.config import SystemConfig

__all__ = ["Twin", "IntegratorState", "RigidState", "Display", "double_integrator", "rigid_body", "get", "init",
           "control", "advance", "rigid_init", "rigid_control", "rigid_advance", "closed_loop", "refresh_mask",
           "init_display", "capture"]


class Twin(NamedTuple):
    """A twin model (see the module docstring for the three functions' signatures)."""

    name: str
    init: Callable[[jax.Array, int], Any]
    control: Callable[..., Any]
    advance: Callable[[Any, float], Any]


# --- the joint-space double integrator (config system.twin_model = "double_integrator") --------------


class IntegratorState(NamedTuple):
    """Attributes: theta ``[I]`` (rad), omega ``[I]`` (rad/s), u ``[I]`` held acceleration (rad/s^2)."""

    theta: jax.Array
    omega: jax.Array
    u: jax.Array


def init(theta0: jax.Array) -> IntegratorState:
    z = jnp.zeros_like(theta0)
    return IntegratorState(theta0, z, z)


def control(tw: IntegratorState, target: jax.Array, target_velocity: jax.Array, kp, kd) -> IntegratorState:
    return tw._replace(u=kp * (target - tw.theta) + kd * (target_velocity - tw.omega))


def advance(tw: IntegratorState, dt: float) -> IntegratorState:
    return tw._replace(theta=tw.theta + tw.omega * dt + 0.5 * tw.u * dt * dt, omega=tw.omega + tw.u * dt)


def _integrator_init(q0: jax.Array, num_joints: int) -> IntegratorState:
    return init(q0[:num_joints])


def _integrator_control(tw: IntegratorState, target, target_velocity, q, kp, kd, slot_s: float) -> IntegratorState:
    return control(tw, target, target_velocity, kp, kd)


def double_integrator() -> Twin:
    """Per-joint PD on a joint-space double integrator (docs/pipeline.md steps 5 and 8)."""
    return Twin("double_integrator", _integrator_init, _integrator_control, advance)


def closed_loop(kp: float, kd: float, period_s: float) -> np.ndarray:
    """The 2x2 matrix A of one control period on (theta - theta*, omega), fixed target, omega* = 0."""
    t = period_s
    return np.array([[1 - kp * t * t / 2, t - kd * t * t / 2], [-kp * t, 1 - kd * t]])


def refresh_mask(cfg: SystemConfig, num_slots: int) -> np.ndarray:
    """``[num_slots]`` bool: True at refresh slots ``ceil(k * 1000 / (render_hz * slot_ms))``."""
    period = Fraction(1000) / (Fraction(cfg.render_hz).limit_denominator(10**6) * Fraction(cfg.slot_ms).limit_denominator(10**6))
    mask = np.zeros(num_slots, bool)
    k = 0
    while True:
        slot = -((-k * period.numerator) // period.denominator)  # ceil(k * period), exactly
        if slot >= num_slots:
            break
        mask[slot] = True
        k += 1
    return mask


class Display(NamedTuple):
    """What the screen holds, as joint configurations: the pose on screen is their forward kinematics,
    taken after the slot scan (:func:`xsys_jax.system.pipeline.observe`), not inside it.

    Attributes: frames ``[L+1, 7]``, the captured configurations (oldest first); shown ``[7]``, the one
    on screen."""

    frames: jax.Array
    shown: jax.Array


def init_display(q0: jax.Array, latency_frames: int) -> Display:
    """Every frame, and the screen, at the initial configuration ``q0 [7]``."""
    return Display(jnp.broadcast_to(q0, (latency_frames + 1, q0.shape[-1])), q0)


def capture(disp: Display, shown: jax.Array) -> Display:
    """A refresh: push the configuration ``shown [7]``; show the one captured L refreshes ago."""
    frames = jnp.concatenate([disp.frames[1:], shown[None, :]], axis=0)
    return Display(frames, frames[0])


# --- the rigid-body twin (config system.twin_model = "mjx") ------------------------------------------


class RigidState(NamedTuple):
    """The Panda's full rigid-body dynamics stepped with MJX, driven by computed-torque PD.

    Attributes:
      qpos, qvel: ``[7]`` joint angles (rad) and velocities (rad/s) of all seven joints.
      torque: ``[7]`` held joint torques (N m), set at control slots.
      theta: ``[I]`` the scheduled joints' angles (a view of qpos, for the pipeline).
    """

    qpos: jax.Array
    qvel: jax.Array
    torque: jax.Array
    theta: jax.Array


def _rigid_model(slot_s: float):
    return _rigid_model_cached(round(float(slot_s), 9))


@functools.lru_cache(maxsize=None)
def _rigid_model_cached(slot_s: float):
    from xsys_jax.system import model as panda
    from xsys_jax.system.kinematics import quiet_import_mjx

    mjx = quiet_import_mjx()

    mj = panda.mj_model().__copy__()
    mj.actuator_gainprm[:] = 0.0  # the twin is driven by joint torques only
    mj.actuator_biasprm[:] = 0.0
    mj.opt.timestep = slot_s
    with jax.ensure_compile_time_eval():
        mx = mjx.put_model(mj)
        d0 = mjx.make_data(mx)
    return mx, d0


def rigid_init(q0: jax.Array, num_joints: int) -> RigidState:
    z = jnp.zeros((7,), jnp.float32)
    q0 = q0.astype(jnp.float32)
    return RigidState(q0, z, z, q0[:num_joints])


def rigid_control(tw: RigidState, target: jax.Array, target_velocity: jax.Array, q_real: jax.Array, kp, kd,
                  slot_s: float) -> RigidState:
    """Computed torque: ``tau = M(q) a + c(q, qd) - passive(qd)`` with the PD acceleration
    ``a = kp (q* - q) + kd (qd* - qd)``; the scheduled joints track the forecast, the others the real arm
    (copied without delay). With an exact model this makes each joint the double integrator of
    :func:`control`, up to MuJoCo's integrator and the torque (not acceleration) being held."""
    from xsys_jax.system.kinematics import quiet_import_mjx

    mjx = quiet_import_mjx()

    n_j = target.shape[0]
    mx, d0 = _rigid_model(slot_s)
    goal = jnp.concatenate([target, q_real[n_j:].astype(target.dtype)])
    goal_vel = jnp.concatenate([target_velocity, jnp.zeros((7 - n_j,), target.dtype)])
    with jax.numpy_rank_promotion("allow"):
        d = mjx.forward(mx, d0.replace(qpos=tw.qpos, qvel=tw.qvel))
        m_full = mjx.full_m(mx, d)
    acc = kp * (goal - tw.qpos) + kd * (goal_vel - tw.qvel)
    torque = m_full @ acc + d.qfrc_bias - d.qfrc_passive
    return tw._replace(torque=torque)


def rigid_advance(tw: RigidState, slot_s: float) -> RigidState:
    from xsys_jax.system.kinematics import quiet_import_mjx

    mjx = quiet_import_mjx()

    mx, d0 = _rigid_model(slot_s)
    with jax.numpy_rank_promotion("allow"):
        d = mjx.step(mx, d0.replace(qpos=tw.qpos, qvel=tw.qvel, qfrc_applied=tw.torque))
    return RigidState(d.qpos, d.qvel, tw.torque, d.qpos[: tw.theta.shape[0]])


def rigid_body() -> Twin:
    """The Panda's rigid-body dynamics stepped with MJX under computed-torque PD (:func:`rigid_control`);
    slow on a CPU."""
    return Twin("mjx", rigid_init, rigid_control, rigid_advance)


_TWINS = {"double_integrator": double_integrator, "mjx": rigid_body}


def get(name: str) -> Twin:
    """The twin of config ``system.twin_model``."""
    if name not in _TWINS:
        raise ValueError(f"unknown twin model {name!r}; known: {', '.join(_TWINS)}")
    return _TWINS[name]()
