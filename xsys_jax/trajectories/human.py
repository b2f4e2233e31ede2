"""Real human arm motion retargeted onto the Panda (docs/design.md section 6).

The recordings (``xsys_jax/data/human_arm_adl.npz``, packed by ``experiments/pack_human_data.py``; see
``xsys_jax/data/SOURCE.md``) are upper-limb joint angles of 16 participants (ADL001..ADL016) doing
activities of daily living (reach forward, reach across, drink, comb hair, both arms): 643 trials at
100 Hz in degrees, 190,898 samples, 31.8 min. Five angles are kept, one per scheduled Panda joint.

Retargeting (:func:`retarget`), one fixed affine map per joint::

    q_i = nominal_i + sign_i * scale_i * (deg2rad(angle_i) - deg2rad(ref_i))

    human angle (column)                    -> joint  sign  scale  ref (deg)   q range over all data (rad)
    shoulder horizontal abd-adduction        -> 1      +1    0.75   -14         [-0.546, +0.521]
    shoulder flexion-extension               -> 2      +1    0.55   -15         [-1.296, -0.120]
    shoulder internal-external rotation      -> 3      +1    0.80    -4         [-0.684, +0.562]
    elbow flexion-extension                  -> 4      -1    0.45    80         [-2.936, -1.673]
    forearm pronation-supination             -> 5      +1    0.50   -10         [-0.486, +0.465]
    (joints 6 and 7 stay at NOMINAL_POSE: pi/2 and pi/4)

with ``nominal = NOMINAL_POSE`` (Franka's ready pose: 0, -pi/4, 0, -3pi/4, 0). How the constants were chosen
from the pooled data of all 16 participants (100 Hz, degrees; min / median / max, and the peak speed
of the 1 kHz cubic upsampling):

    column       min     median   max     peak speed (rad/s)   Panda limit (rad/s)
    horiz abd   -55.7    -13.5    25.8     2.60                 2.175
    flexion     -68.2    -14.7    54.4     3.74                 2.175
    rotation    -53.0     -4.4    36.3     2.51                 2.175
    elbow        -7.0     79.7   153.9     4.44                 2.175
    pronation   -65.7    -10.2    43.2     4.87                 2.61

* Scale. Human peak joint speeds exceed the Panda's velocity limits (the elbow's by a factor of 2), so a
  scale of 1 cannot keep the recordings within the limits. Each scale is the largest multiple of 0.05
  (at most 1) for which the peak speed of the whole data set stays within 95 % of the joint's limit:
  0.75, 0.55, 0.80, 0.45, 0.50 (peaks at 90, 95, 92, 92, 93 % of the limits). The map stays affine, so
  the time course of every movement is kept; only its amplitude shrinks.
* Reference. For joints 1, 2, 3 and 5, ref is the pooled median rounded to a whole degree, so the typical
  human posture maps onto the Panda's ready pose. With the scales above the whole range then lies far
  inside the limits (the tightest is joint 2, 0.47 rad from its lower limit; joints 1, 3, 5 keep more
  than 2.2 rad).
* Elbow. The sign is -1: flexion makes q4 more negative, as on the Panda, whose elbow is straight at its
  upper limit -0.0698. ref = 80 deg (the pooled median flexion, rounded) maps onto the nominal -3pi/4, so
  the retargeted arm works in front of the robot like the ready pose rather than with a nearly straight
  elbow behind the base: q4 = -3pi/4 - 0.45 * (elbow - 80 deg). The largest flexion (154 deg) gives
  -2.936 rad, 0.136 rad from the lower limit; the largest hyperextension (-7 deg) gives -1.673.

No sample of any trial needs clipping: every trial of every participant, after the 1 kHz upsampling,
stays at least 0.05 rad inside the position limits (the smallest margin is 0.136 rad, joint 4) and below
the velocity limits (tests/test_human.py checks all shipped data).

Recordings (:func:`participant_trajectory`). A participant's trials (in file-name order: task A/C/D/F,
side L/R, repetition) are retargeted, upsampled 100 Hz -> 1 kHz by :func:`resample_cubic` (exact at the
100 Hz samples), and joined into one continuous recording: between consecutive trials a minimum-jerk
transition ``q = q_end + (q_start - q_end) s(u)``, ``s(u) = 10u^3 - 15u^4 + 6u^5``, runs for
``D = max(0.3 s, max_i 1.875 |dq_i| / (0.5 qd_max_i))`` (rounded up to whole ms), so no joint exceeds
50 % of its velocity limit while moving between trials.

Episodes (:func:`human_episodes`) are windows cut from the recordings. A recording shorter than the
episode (none of the shipped ones is, the shortest is 117 s) is tiled back and forth (forward, then
time-reversed, then forward, ...) up to the episode's length rather than rejected: the time-reversed
repeat keeps the position continuous and the speed within the limits.
"""

from __future__ import annotations

import csv
import functools
import math
import re
from importlib import resources
from os import PathLike

import jax.numpy as jnp
import numpy as np

from xsys_jax.system import model as panda
from xsys_jax.trajectories.types import RATE_HZ, Trajectory, resample_cubic

__all__ = [
    "ADL_COLUMNS",
    "ADL_RATE_HZ",
    "RETARGET_JOINTS",
    "RETARGET_SIGN",
    "RETARGET_SCALE",
    "RETARGET_REF_DEG",
    "MIN_TRANSITION_S",
    "TRANSITION_VEL_FRACTION",
    "load_adl_csv",
    "retarget",
    "upsample",
    "transition_slots",
    "min_jerk_transition",
    "tile_back_and_forth",
    "participants",
    "participant_id",
    "trial_spans",
    "participant_trajectory",
    "human_trajectories",
    "episode_starts",
    "human_episodes",
    "split_participants",
]

ADL_RATE_HZ = 100.0  # the recordings' sample rate; row k is at k / 100 s

# The five columns kept, in the order of RETARGET_JOINTS (header names as in the recordings).
ADL_COLUMNS = (
    "Shoulder horiz abd-adduction",
    "Shoulder flexion-extension",
    "Shoulder internal-external rotation",
    "elbow flexion-extension",
    "forearm pronation-supination",
)
RETARGET_JOINTS = (0, 1, 2, 3, 4)  # Panda joints 1..5 (0-based)
RETARGET_SIGN = np.array([1.0, 1.0, 1.0, -1.0, 1.0])
RETARGET_SCALE = np.array([0.75, 0.55, 0.80, 0.45, 0.50])
RETARGET_REF_DEG = np.array([-14.0, -15.0, -4.0, 80.0, -10.0])

MIN_TRANSITION_S = 0.3  # shortest transition between trials (s)
TRANSITION_VEL_FRACTION = 0.5  # a transition's peak speed, as a fraction of each joint's limit
_MJ_PEAK_VEL = 1.875  # max of s'(u) for s(u) = 10u^3 - 15u^4 + 6u^5, at u = 1/2

_DATA_FILE = "data/human_arm_adl.npz"
_ID_RE = re.compile(r"^(?:ADL)?0*(\d{1,3})$", re.IGNORECASE)


# ---------------------------------------------------------------------------------------------------
# The CSV files


def _norm(name: str) -> str:
    return " ".join(name.strip().lower().split())


def load_adl_csv(path: str | PathLike) -> np.ndarray:
    """The five retargeting angles of one recording, ``[N, 5]`` float32 degrees at 100 Hz.

    The file has a header row naming its columns (the five of :data:`ADL_COLUMNS` among them, found by
    name, case-insensitively) and one row per sample. Every cell of every row must be a finite number,
    and every row must have as many cells as the header; otherwise ``ValueError`` names the file, the row
    (data rows count from 1; the file line is given too) and the column.
    """
    path = str(path)
    with open(path, newline="", encoding="utf-8-sig") as f:
        rows = list(csv.reader(f))
    if not rows:
        raise ValueError(f"{path}: empty file (expected a header row and data rows)")
    header = [c.strip() for c in rows[0]]
    index = {_norm(c): j for j, c in enumerate(header)}
    missing = [c for c in ADL_COLUMNS if _norm(c) not in index]
    if missing:
        raise ValueError(f"{path}: header (line 1) lacks column(s) {missing}; it has {header}")
    keep = [index[_norm(c)] for c in ADL_COLUMNS]
    out = []
    for line, cells in enumerate(rows[1:], start=2):
        row = line - 1
        if not cells or all(not c.strip() for c in cells):
            continue  # blank line
        if len(cells) != len(header):
            raise ValueError(
                f"{path}: row {row} (line {line}): {len(cells)} columns, the header has {len(header)}"
            )
        values = []
        for j, cell in enumerate(cells):
            try:
                v = float(cell)
            except ValueError:
                raise ValueError(
                    f"{path}: row {row} (line {line}), column {j + 1} {header[j]!r}: not a number: {cell!r}"
                ) from None
            if not math.isfinite(v):
                raise ValueError(
                    f"{path}: row {row} (line {line}), column {j + 1} {header[j]!r}: non-finite value {cell!r}"
                )
            values.append(v)
        out.append([values[j] for j in keep])
    if len(out) < 2:
        raise ValueError(f"{path}: {len(out)} data row(s); a recording needs at least 2")
    return np.asarray(out, dtype=np.float32)


# ---------------------------------------------------------------------------------------------------
# Retargeting and resampling


def retarget(angles_deg: np.ndarray) -> np.ndarray:
    """Human angles ``[..., 5]`` (deg, :data:`ADL_COLUMNS` order) -> Panda joint angles ``[..., 7]`` (rad).

    ``q_i = nominal_i + sign_i * scale_i * (deg2rad(angle_i) - deg2rad(ref_i))`` for joints 1..5
    (module docstring); joints 6 and 7 at :data:`~xsys_jax.system.model.NOMINAL_POSE`. Float64.
    """
    a = np.asarray(angles_deg, dtype=np.float64)
    if a.shape[-1] != len(ADL_COLUMNS):
        raise ValueError(f"retarget expects [..., {len(ADL_COLUMNS)}] angles, got shape {a.shape}")
    q = np.broadcast_to(panda.NOMINAL_POSE, a.shape[:-1] + (panda.NUM_JOINTS,)).copy()
    j = list(RETARGET_JOINTS)
    q[..., j] = panda.NOMINAL_POSE[j] + RETARGET_SIGN * RETARGET_SCALE * (np.deg2rad(a) - np.deg2rad(RETARGET_REF_DEG))
    return q


def upsample(q: np.ndarray, rate_in_hz: float = ADL_RATE_HZ) -> np.ndarray:
    """Samples ``q [N, J]`` at ``rate_in_hz`` -> ``[(N - 1) * RATE_HZ / rate_in_hz + 1, J]`` at 1 kHz,
    cubic Hermite (exact at the input samples: output row ``10 k`` is input row ``k`` at 100 Hz)."""
    t = np.arange(len(q)) / rate_in_hz
    return resample_cubic(t, q, RATE_HZ)


def transition_slots(q_from: np.ndarray, q_to: np.ndarray) -> int:
    """Duration (slots of 1 ms) of the minimum-jerk move ``q_from [7] -> q_to [7]`` (rad): long enough that
    no joint exceeds :data:`TRANSITION_VEL_FRACTION` of its velocity limit, and at least
    :data:`MIN_TRANSITION_S`."""
    qd_max = panda.limits().qd_max[: len(q_from)]
    dq = np.abs(np.asarray(q_to, np.float64) - np.asarray(q_from, np.float64))
    d = max(MIN_TRANSITION_S, float(np.max(_MJ_PEAK_VEL * dq / (TRANSITION_VEL_FRACTION * qd_max))))
    return int(math.ceil(d * RATE_HZ - 1e-9))


def min_jerk_transition(q_from: np.ndarray, q_to: np.ndarray, num_slots: int) -> np.ndarray:
    """The samples strictly between ``q_from [J]`` (at slot 0) and ``q_to [J]`` (at slot ``num_slots``) of
    a minimum-jerk move, ``[num_slots - 1, J]`` rad: ``q_from + (q_to - q_from) s(k / num_slots)``."""
    u = np.arange(1, num_slots, dtype=np.float64) / num_slots
    s = u**3 * (10.0 + u * (-15.0 + 6.0 * u))
    q_from = np.asarray(q_from, np.float64)
    return q_from + s[:, None] * (np.asarray(q_to, np.float64) - q_from)


def tile_back_and_forth(q: np.ndarray, length: int) -> np.ndarray:
    """``q [T, J]`` repeated forward, time-reversed, forward, ... (turning points not repeated) and cut
    to ``[length, J]``: continuous in position, speeds unchanged. ``q`` itself when long enough."""
    if len(q) >= length:
        return q[:length]
    if len(q) < 2:
        return np.repeat(q[:1], length, axis=0)
    period = np.concatenate([q, q[-2:0:-1]])  # forward then back, ending just before q[0]
    reps = -(-length // len(period))
    return np.concatenate([period] * reps)[:length]


# ---------------------------------------------------------------------------------------------------
# The shipped recordings


@functools.lru_cache(maxsize=None)
def _data() -> dict[str, np.ndarray]:
    with resources.files("xsys_jax").joinpath(_DATA_FILE).open("rb") as f:
        with np.load(f, allow_pickle=False) as z:
            d = {k: z[k] for k in z.files}
    for v in d.values():
        v.setflags(write=False)
    return d


def participants() -> list[str]:
    """IDs of the shipped participants, sorted: ``["ADL001", ..., "ADL016"]``."""
    return sorted(set(_data()["participant"].tolist()))


def participant_id(participant: int | str) -> str:
    """Canonical ID (``"ADL003"``) of ``3``, ``"3"``, ``"adl003"`` or ``"ADL003"``; ``ValueError`` if unknown."""
    m = _ID_RE.match(str(participant).strip())
    pid = f"ADL{int(m.group(1)):03d}" if m else None
    known = participants()
    if pid not in known:
        raise ValueError(f"unknown participant {participant!r}; available: {known[0]}..{known[-1]} ({len(known)})")
    return pid


def _trials(pid: str) -> list[tuple[str, np.ndarray]]:
    """``(trial_name, angles_deg [N, 5])`` of one participant's trials, in stored order."""
    d = _data()
    off = d["trial_offsets"]
    return [
        (str(d["trial_name"][k]), d["angles_deg"][off[k] : off[k + 1]])
        for k in np.nonzero(d["participant"] == pid)[0]
    ]


@functools.lru_cache(maxsize=None)
def _recording(pid: str) -> tuple[np.ndarray, tuple[tuple[str, int, int], ...]]:
    """One participant's continuous 1 kHz recording ``[T, 7]`` float32 rad and its trial spans."""
    pieces, spans, n, prev = [], [], 0, None
    for name, angles in _trials(pid):
        q = upsample(retarget(angles))
        if prev is not None:
            bridge = min_jerk_transition(prev, q[0], transition_slots(prev, q[0]))
            pieces.append(bridge)
            n += len(bridge)
        pieces.append(q)
        spans.append((name, n, n + len(q)))
        n += len(q)
        prev = q[-1]
    out = np.concatenate(pieces).astype(np.float32)
    out.setflags(write=False)
    return out, tuple(spans)


def trial_spans(participant: int | str) -> list[tuple[str, int, int]]:
    """``(trial_name, start, stop)`` slots of each trial in :func:`participant_trajectory`'s recording
    (slots between one trial's stop and the next one's start are the transition)."""
    return list(_recording(participant_id(participant))[1])


def participant_trajectory(participant: int | str) -> Trajectory:
    """All trials of one participant as one continuous 1 kHz recording, ``q [T, 7]`` float32 rad."""
    pid = participant_id(participant)
    return Trajectory(q=jnp.asarray(_recording(pid)[0]), source="human", name=pid)


def _ids(participants_: list[int | str] | tuple | None) -> list[str]:
    if participants_ is None:
        return participants()
    if isinstance(participants_, (int, str)):
        participants_ = [participants_]
    ids = [participant_id(p) for p in participants_]
    if not ids:
        raise ValueError("no participants given")
    return ids


def human_trajectories(participants: list[int | str] | None = None) -> list[Trajectory]:
    """:func:`participant_trajectory` of each participant (default: all shipped ones)."""
    return [participant_trajectory(p) for p in _ids(participants)]


def episode_starts(
    num_slots: int, participants: list[int | str] | None = None, stride: int | None = None
) -> list[tuple[str, int]]:
    """``(participant, start slot)`` of each window :func:`human_episodes` cuts, in its batch order:
    participants in the given order, windows at ``0, stride, 2 stride, ...`` (default stride: num_slots)
    as long as they fit; a recording shorter than ``num_slots`` gives one window at 0 (tiled)."""
    num_slots, stride = int(num_slots), int(num_slots if stride is None else stride)
    if num_slots < 1 or stride < 1:
        raise ValueError(f"num_slots and stride must be >= 1, got {num_slots} and {stride}")
    out = []
    for pid in _ids(participants):
        total = len(_recording(pid)[0])
        out.extend((pid, s) for s in range(0, max(total - num_slots, 0) + 1, stride))
    return out


def human_episodes(
    num_slots: int, participants: list[int | str] | None = None, stride: int | None = None
) -> Trajectory:
    """A batch of episodes, ``q [B, num_slots, 7]`` float32 rad: the windows of :func:`episode_starts`
    cut from the participants' recordings (tiled back and forth where a recording is shorter)."""
    starts = episode_starts(num_slots, participants, stride)
    q = np.stack([tile_back_and_forth(_recording(pid)[0], num_slots + s)[s:] for pid, s in starts])
    ids = list(dict.fromkeys(pid for pid, _ in starts))
    stride = num_slots if stride is None else int(stride)
    return Trajectory(
        q=jnp.asarray(q), source="human", name=f"{'+'.join(ids)}[slots={num_slots},stride={stride}]"
    )


def split_participants(test_fraction: float = 0.25, seed: int = 0) -> tuple[list[str], list[str]]:
    """A held-out split of the participants, ``(train_ids, test_ids)``, each sorted: ``round(test_fraction
    * n)`` participants (at least 1, at most n - 1) drawn by a fixed permutation of ``seed``."""
    if not 0.0 < test_fraction < 1.0:
        raise ValueError(f"test_fraction must be in (0, 1), got {test_fraction}")
    ids = participants()
    n_test = min(max(1, round(test_fraction * len(ids))), len(ids) - 1)
    perm = np.random.default_rng(seed).permutation(len(ids))
    test = sorted(ids[i] for i in perm[:n_test])
    return [p for p in ids if p not in test], test
