"""User recordings of the arm: CSV, NPY/NPZ and ROS 2 MCAP (``sensor_msgs/msg/JointState``) files.

Every loader reads the whole file, checks it (see :func:`load_trajectory`), and only then returns a
:class:`~xsys_jax.trajectories.types.Trajectory` resampled linearly to 1 kHz from the first time
stamp. A bad file raises :class:`TrajectoryFileError`, whose message names the file and, where it
applies, the row and the column; nothing partial is ever returned.

Rows are counted as a person reading the file would: the line number (header included, first line 1)
for CSV, the 1-based array row for NPY/NPZ, the 1-based message number on the topic for MCAP.
"""

from __future__ import annotations

import csv
import dataclasses
import os
import re
from collections.abc import Sequence
from pathlib import Path

import jax.numpy as jnp
import numpy as np

from xsys_jax.errors import UserError
from xsys_jax.system import model as panda
from xsys_jax.trajectories.types import RATE_HZ, Trajectory, resample_linear

__all__ = [
    "TrajectoryFileError",
    "JOINT_STATE_MSGDEF",
    "JOINT_STATE_SCHEMA",
    "MAX_GAP_S",
    "LIMIT_TOL",
    "load_csv",
    "load_npy",
    "load_mcap",
    "load_trajectory",
    "write_joint_state_mcap",
    "write_joint_states_mcap",
]

MAX_GAP_S = 1.0  # s; a longer hole between samples would be bridged by interpolation
LIMIT_TOL = 1e-6  # rad
UNITS = ("rad", "deg")
TIME_COLUMNS = {  # name -> seconds per unit (None: "timestamp", in s, ms, us or ns, told by its magnitude)
    "time": 1.0, "t": 1.0, "time_s": 1.0, "seconds": 1.0, "time_ms": 1e-3, "time_us": 1e-6, "time_ns": 1e-9,
    "timestamp": None, "header.stamp": 1e-9, "field.header.stamp": 1e-9, "%time": 1e-9,
}
_TIME_PREFERENCE = ("header.stamp", "field.header.stamp")  # a ROS export's stamp wins over its %time (receipt)
_JOINT_RE = re.compile(r"^(?:panda_joint|joint|q)([1-7])$")
_ROS_JOINT_RE = re.compile(r"^(?:panda_)?joint([1-7])$")
_EXPECTED_COLUMNS = (
    "a time column (time, t, time_s or seconds in s; time_ms, time_us or time_ns; timestamp in s, ms, us or "
    "ns; a ROS export's header.stamp or %time in ns) and joint columns joint1..joint7 "
    "(or panda_joint1..panda_joint7, or q1..q7), at least joints 1..N with none skipped"
)

JOINT_STATE_SCHEMA = "sensor_msgs/msg/JointState"
_JOINT_STATE_SCHEMAS = (JOINT_STATE_SCHEMA, "sensor_msgs/JointState")
_SEP = "=" * 80
_MCAP_MAGIC = b"\x89MCAP0\r\n"
JOINT_STATE_MSGDEF = f"""\
# This is a message that holds data to describe the state of a set of torque controlled joints.
#
# The state of each joint (revolute or prismatic) is defined by:
#  * the position of the joint (rad or m),
#  * the velocity of the joint (rad/s or m/s) and
#  * the effort that is applied in the joint (Nm or N).
#
# Each joint is uniquely identified by its name
# The header specifies the time at which the joint states were recorded. All the joint states
# in one message have to be recorded at the same time.
#
# This message consists of a multiple arrays, one for each part of the joint state.
# The goal is to make each of the fields optional. When e.g. your joints have no
# effort associated with them, you can leave the effort array empty.
#
# All arrays in this message should have the same size, or be empty.
# This is the only way to uniquely associate the joint name with the correct
# states.

std_msgs/Header header

string[] name
float64[] position
float64[] velocity
float64[] effort

{_SEP}
MSG: std_msgs/Header
# Standard metadata for higher-level stamped data types.
# This is generally used to communicate timestamped data
# in a particular coordinate frame.

# Two-integer timestamp that is expressed as seconds and nanoseconds.
builtin_interfaces/Time stamp

# Transform frame with which this data is associated.
string frame_id

{_SEP}
MSG: builtin_interfaces/Time
# This message communicates ROS Time defined here:
# https://design.ros2.org/articles/clock_and_time.html

# The seconds component, valid over all int32 values.
int32 sec

# The nanoseconds component, valid in the range [0, 10e9).
uint32 nanosec
"""
"""The ROS 2 ``sensor_msgs/msg/JointState`` definition with its dependencies, in the concatenated
form rosbag2 stores in MCAP schema records."""


class TrajectoryFileError(UserError):
    """A trajectory file that cannot be used, and where in it the problem is.

    Attributes:
      path: the file (as given).
      row: 1-based row as a person counts it (CSV: line number, header included; NPY/NPZ: array row;
        MCAP: message number on the topic), or None.
      column: the column (CSV header name, NPY column name, MCAP joint name or time field), or None.
      reason: the message without the location prefix.
    """

    def __init__(self, path, reason: str, row: int | None = None, column: str | None = None, row_word: str = "row"):
        self.path = str(path)
        self.row = None if row is None else int(row)
        self.column = column
        self.reason = reason
        self.row_word = row_word
        where = [self.path]
        if self.row is not None:
            where.append(f"{row_word} {self.row}")
        if column is not None:
            where.append(f"column {column!r}")
        super().__init__(f"{', '.join(where)}: {reason}")

    def __reduce__(self):
        return (type(self), (self.path, self.reason, self.row, self.column, self.row_word))


# --------------------------------------------------------------------------------------------------
# The common table every format is parsed into, and its checks.


@dataclasses.dataclass(frozen=True)
class _Table:
    """Samples read from a file, before any check.

    Attributes:
      path: the file.
      t: sample times ``[N]`` (s, float64; for MCAP relative to the first message).
      q: joint angles ``[N, J]`` in the file's units (float64), columns are Panda joints 1..J.
      rows: human row number of each sample ``[N]`` (int).
      row_word: "line", "row" or "message".
      time_column: name of the time column.
      joint_columns: names of the J joint columns.
      stamp_ns: for MCAP, the integer time stamps ``[N]`` (ns) shown in messages; else None.
    """

    path: str
    t: np.ndarray
    q: np.ndarray
    rows: np.ndarray
    row_word: str
    time_column: str
    joint_columns: tuple[str, ...]
    stamp_ns: np.ndarray | None = None

    def error(self, reason: str, i: int | None = None, column: str | None = None) -> TrajectoryFileError:
        """Error at sample index ``i`` (0-based) of this table."""
        row = None if i is None else int(self.rows[i])
        return TrajectoryFileError(self.path, reason, row, column, self.row_word)

    def time_text(self, i: int) -> str:
        if self.stamp_ns is not None:
            sec, nsec = divmod(int(self.stamp_ns[i]), 1_000_000_000)
            return f"{sec}.{nsec:09d} s"
        return f"{self.t[i]:.9g} s"


def _check_units(path, units: str) -> None:
    if units not in UNITS:
        raise TrajectoryFileError(path, f"units must be 'rad' or 'deg', got {units!r}")


def _check_count(tab: _Table) -> None:
    n = len(tab.t)
    if n == 0:
        raise tab.error("no samples (header only, or no data)")
    if n < 2:
        raise tab.error(f"only {n} sample; a trajectory needs at least 2", 0)


def _check_finite(tab: _Table) -> None:
    """First non-finite value in reading order (row by row, time column first)."""
    values = np.concatenate([tab.t[:, None], tab.q], axis=1)
    bad = ~np.isfinite(values)
    if bad.any():
        i, j = np.argwhere(bad)[0]
        column = tab.time_column if j == 0 else tab.joint_columns[j - 1]
        raise tab.error(f"value {values[i, j]} is not a finite number", i, column)


def _check_time(tab: _Table) -> None:
    """Strictly increasing, and no gap over :data:`MAX_GAP_S`."""
    dt = np.diff(tab.t)
    if tab.stamp_ns is not None:
        dt_ns = np.diff(tab.stamp_ns)
        nonincreasing = np.flatnonzero(dt_ns <= 0)
    else:
        nonincreasing = np.flatnonzero(~(dt > 0))
    if nonincreasing.size:
        k = nonincreasing[0] + 1
        raise tab.error(
            f"time is not strictly increasing: {tab.time_text(k)} is not after the previous sample's "
            f"{tab.time_text(k - 1)} ({tab.row_word} {tab.rows[k - 1]})",
            k,
            tab.time_column,
        )
    gaps = np.flatnonzero(dt > MAX_GAP_S + 1e-9)
    if gaps.size:
        k = gaps[0] + 1
        raise tab.error(
            f"gap of {dt[k - 1]:.6g} s between {tab.row_word}s {tab.rows[k - 1]} and {tab.rows[k]} "
            f"({tab.time_text(k - 1)} -> {tab.time_text(k)}); at most {MAX_GAP_S:g} s is allowed, the "
            f"trajectory would be interpolated across the hole",
            k,
            tab.time_column,
        )


def _within_limits(q_rad: np.ndarray) -> np.ndarray:
    """Mask ``[N, J]`` of values inside the limits of Panda joints 1..J (with :data:`LIMIT_TOL`)."""
    lim = panda.limits()
    j = q_rad.shape[1]
    return (q_rad >= lim.q_min[:j] - LIMIT_TOL) & (q_rad <= lim.q_max[:j] + LIMIT_TOL)


def _to_radians(tab: _Table, units: str) -> np.ndarray:
    """Joint angles ``[N, J]`` (rad), after checking the position limits."""
    q_rad = np.deg2rad(tab.q) if units == "deg" else tab.q
    ok = _within_limits(q_rad)
    if ok.all():
        return q_rad
    i, j = np.argwhere(~ok)[0]
    lim = panda.limits()
    value = tab.q[i, j]
    lo, hi = lim.q_min[j], lim.q_max[j]
    side, bound = ("below the lower", lo) if q_rad[i, j] < lo else ("above the upper", hi)
    if units == "deg":
        reason = (
            f"{value:.6g} deg ({q_rad[i, j]:.6g} rad) is {side} limit {bound:.6g} rad "
            f"({np.rad2deg(bound):.6g} deg) of Panda joint {j + 1}"
        )
    else:
        reason = f"{value:.6g} rad is {side} limit {bound:.6g} rad of Panda joint {j + 1}"
        if _within_limits(np.deg2rad(tab.q)).all() or np.abs(tab.q).max() > 2 * np.pi:
            reason += "; this looks like degrees; pass units='deg'"
    raise tab.error(reason, i, tab.joint_columns[j])


def _to_trajectory(tab: _Table, units: str, source: str) -> Trajectory:
    """Check ``tab`` and resample it to 1 kHz with all seven joints (missing ones at the nominal pose)."""
    _check_count(tab)
    _check_finite(tab)
    _check_time(tab)
    q_rad = _to_radians(tab, units)
    full = np.empty((len(tab.t), panda.NUM_JOINTS))
    full[:] = panda.NOMINAL_POSE
    full[:, : q_rad.shape[1]] = q_rad
    q = resample_linear(tab.t - tab.t[0], full, RATE_HZ).astype(np.float32)
    return Trajectory(q=jnp.asarray(q), source=source, name=tab.path)


# --------------------------------------------------------------------------------------------------
# Column names (CSV header, NPY column names).


def _joint_number(name: str) -> int | None:
    """Panda joint number 1..7 of a column name (``joint3``, ``panda_joint3``, ``q3``), else None."""
    m = _JOINT_RE.match(name.strip().lower())
    return int(m.group(1)) if m else None


@dataclasses.dataclass(frozen=True)
class _Columns:
    """Where the samples are in a table of named columns.

    Attributes:
      time: index of the time column; time_scale: seconds per unit of it (None: told by the magnitude,
        :func:`_timestamp_scale`).
      joints: indices of the columns of Panda joints 1..J, in joint order.
    """

    time: int
    time_scale: float | None
    joints: tuple[int, ...]


def _timestamp_scale(t: np.ndarray) -> float:
    """Seconds per unit of a ``timestamp`` column: epoch-like values name their unit by their size (about
    1.7e9 s, 1.7e12 ms, 1.7e15 us, 1.7e18 ns); otherwise (e.g. from 0) seconds."""
    first = float(np.nanmax(np.abs(t[:1]))) if len(t) else 0.0
    for limit, scale in ((1e17, 1e-9), (1e14, 1e-6), (1e11, 1e-3)):
        if first >= limit:
            return scale
    return 1.0


def _seconds(t: np.ndarray, scale: float | None) -> np.ndarray:
    """A time column in seconds; epoch-like times (over 1e6 s) from their first sample, so that float64
    keeps their sub-millisecond steps."""
    scale = _timestamp_scale(t) if scale is None else scale
    if len(t) and np.isfinite(t[0]) and abs(t[0] * scale) > 1e6:
        return (t - t[0]) * scale
    return t * scale


def _map_columns(
    path, names: Sequence[str], joints: Sequence[str] | None, header_row: int | None, row_word: str
) -> _Columns:
    """Find the time and joint columns among ``names``; ``joints`` (optional) names joints 1..J explicitly."""

    def fail(reason, column=None):
        return TrajectoryFileError(path, reason, header_row, column, row_word)

    keys = [n.strip().lower() for n in names]
    seen: dict[str, int] = {}
    for k, key in enumerate(keys):
        if not key:
            continue
        if key in seen:
            raise fail(f"duplicate column: {names[k]!r} is both column {seen[key] + 1} and column {k + 1}", names[k])
        seen[key] = k
    found = f"found columns {list(names)}"

    time_cols = [k for k, key in enumerate(keys) if key in TIME_COLUMNS]
    stamped = [k for k in time_cols if keys[k] in _TIME_PREFERENCE]
    if stamped and len(time_cols) == 2 and "%time" in (keys[k] for k in time_cols):
        time_cols = stamped
    if not time_cols:
        raise fail(f"missing time column; expected {_EXPECTED_COLUMNS}; {found}", "time")
    if len(time_cols) > 1:
        a, b = (names[k] for k in time_cols[:2])
        raise fail(f"duplicate columns: {a!r} and {b!r} are both time columns", b)
    time = time_cols[0]

    if joints is not None:
        if not 1 <= len(joints) <= panda.NUM_JOINTS:
            raise fail(f"joints must name 1..{panda.NUM_JOINTS} columns, got {list(joints)}")
        idx = []
        for want in joints:
            key = want.strip().lower()
            if seen.get(key) in idx:
                raise fail(f"duplicate columns: {want!r} is given twice in joints={list(joints)}", want)
            if key not in seen:
                raise fail(f"missing joint column {want!r} (given in joints={list(joints)}); {found}", want)
            idx.append(seen[key])
        return _Columns(time, TIME_COLUMNS[keys[time]], tuple(idx))

    by_joint: dict[int, int] = {}
    for k, name in enumerate(names):
        j = _joint_number(name)
        if j is None:
            continue
        if j in by_joint:
            raise fail(
                f"duplicate columns: {names[by_joint[j]]!r} and {name!r} are both Panda joint {j}", name
            )
        by_joint[j] = k
    n = max(by_joint, default=0)
    missing = [f"joint{j}" for j in range(1, max(n, 1) + 1) if j not in by_joint]
    if missing:
        raise fail(f"missing joint columns {missing}; expected {_EXPECTED_COLUMNS}; {found}", missing[0])
    return _Columns(time, TIME_COLUMNS[keys[time]], tuple(by_joint[j] for j in range(1, n + 1)))


def _table_from_matrix(
    path, values: np.ndarray, names: Sequence[str], cols: _Columns, rows: np.ndarray, row_word: str
) -> _Table:
    """Pick the mapped columns of ``values [N, C]`` (float64)."""
    return _Table(
        path=str(path),
        t=_seconds(values[:, cols.time], cols.time_scale),
        q=values[:, list(cols.joints)].reshape(len(values), len(cols.joints)),
        rows=rows,
        row_word=row_word,
        time_column=names[cols.time],
        joint_columns=tuple(names[k] for k in cols.joints),
    )


# --------------------------------------------------------------------------------------------------
# Files.


def _check_readable(path) -> None:
    p = Path(path)
    if not p.exists():
        raise TrajectoryFileError(path, "file not found")
    if not p.is_file():
        raise TrajectoryFileError(path, "not a regular file")
    if not os.access(p, os.R_OK):
        raise TrajectoryFileError(path, "file is not readable (permission denied)")
    if p.stat().st_size == 0:
        raise TrajectoryFileError(path, "file is empty")


def _read_text(path) -> str:
    _check_readable(path)
    try:
        return Path(path).read_text(encoding="utf-8-sig")
    except (OSError, UnicodeDecodeError) as e:
        raise TrajectoryFileError(path, f"cannot read file as UTF-8 text: {e}") from e


def _parse_float(text: str) -> float:
    """A cell's number; raises ValueError for anything but a plain float (blank included)."""
    text = text.strip()
    if not text:
        raise ValueError("empty")
    return float(text)


def load_csv(path, units: str = "rad", joints: Sequence[str] | None = None) -> Trajectory:
    """A comma-separated file with a header line, resampled to 1 kHz.

    Columns: a time column (:data:`TIME_COLUMNS`: ``time``, ``t``, ``time_s`` (s), ``time_ms``, ``time_ns``,
    ``timestamp`` (unit told by its magnitude), a ROS export's ``header.stamp`` (ns), ...), and joint columns ``joint1..7``
    (or ``panda_joint1..7``, ``q1..7``, any case, any order) for at least joints 1..N without gaps;
    joints N+1..7 are filled with :data:`xsys_jax.system.model.NOMINAL_POSE`. Other columns are ignored.
    Blank lines and lines starting with ``#`` are skipped.

    Args:
      path: the file.
      units: "rad" or "deg" for the joint columns.
      joints: optional header names of the columns holding joints 1..J, in order (overrides the naming
        convention above).

    Returns:
      Trajectory with ``q [T, 7]`` float32 (rad) at 1 kHz from the first time stamp, ``source="csv"``,
      ``name=str(path)``.

    Raises:
      TrajectoryFileError: on any problem (see :func:`load_trajectory`); ``row`` is the line number.
    """
    _check_units(path, units)
    text = _read_text(path)
    lines = [(n, fields) for n, fields in _csv_records(path, text) if fields and fields[0].strip()[:1] != "#"]
    lines = [(n, f) for n, f in lines if any(c.strip() for c in f)]
    if not lines:
        raise TrajectoryFileError(path, "file is empty (no header line)")
    header_line, header = lines[0]
    names = [h.strip() for h in header]
    cols = _map_columns(path, names, joints, header_line, "line")
    data = lines[1:]
    if not data:
        raise TrajectoryFileError(path, "header only: no data rows after the header", header_line, None, "line")
    values = np.full((len(data), len(names)), np.nan)
    used = (cols.time, *cols.joints)
    for r, (line, fields) in enumerate(data):
        if len(fields) != len(names):
            raise TrajectoryFileError(
                path, f"{len(fields)} fields, but the header has {len(names)}", line, None, "line"
            )
        for k in used:
            try:
                values[r, k] = _parse_float(fields[k])
            except ValueError:
                raise TrajectoryFileError(
                    path, f"cell {fields[k].strip()!r} is not a number", line, names[k], "line"
                ) from None
    tab = _table_from_matrix(path, values, names, cols, np.array([n for n, _ in data]), "line")
    return _to_trajectory(tab, units, "csv")


def _csv_records(path, text: str):
    """``(line number of the record's first line, fields)`` for each CSV record (1-based lines)."""
    reader = csv.reader(text.splitlines(keepends=True))
    start = 1
    try:
        for fields in reader:
            yield start, fields
            start = reader.line_num + 1
    except csv.Error as e:
        raise TrajectoryFileError(path, f"malformed CSV: {e}", reader.line_num, None, "line") from e


def load_npy(path, units: str = "rad", columns: Sequence[str] | None = None) -> Trajectory:
    """A ``.npy`` array ``[N, 1 + J]`` (time in s, then joints 1..J, J in 1..7) or a ``.npz`` with
    arrays ``time [N]`` (s) and ``q [N, J]``, resampled to 1 kHz.

    Joints J+1..7 are filled with :data:`xsys_jax.system.model.NOMINAL_POSE`.

    Args:
      path: the file.
      units: "rad" or "deg" for the joint angles.
      columns: optional names of the array's columns (for ``.npz``, of ``[time, q...]``), read with the
        same conventions as a CSV header (:data:`TIME_COLUMNS`, ``joint1..7``/``q1..7``; others
        ignored). Default ``("time", "joint1", ..., "jointJ")``.

    Returns:
      Trajectory ``q [T, 7]`` float32 (rad) at 1 kHz, ``source="npy"``, ``name=str(path)``.

    Raises:
      TrajectoryFileError: on any problem (see :func:`load_trajectory`); ``row`` is the 1-based array row.
    """
    _check_units(path, units)
    _check_readable(path)
    values = _read_array(path)
    if values.ndim != 2 or values.shape[0] == 0:
        raise TrajectoryFileError(path, f"expected an array [N, 1+J] with N >= 1 rows, got shape {values.shape}")
    c = values.shape[1]
    if columns is None:
        if not 2 <= c <= 1 + panda.NUM_JOINTS:
            raise TrajectoryFileError(
                path, f"expected 2..{1 + panda.NUM_JOINTS} columns (time, then joints 1..J), got shape {values.shape}"
            )
        names = ["time", *(f"joint{j}" for j in range(1, c))]
    else:
        names = [str(n) for n in columns]
        if len(names) != c:
            raise TrajectoryFileError(
                path, f"columns gives {len(names)} names, but the array has {c} columns (shape {values.shape})"
            )
    cols = _map_columns(path, names, None, None, "row")
    tab = _table_from_matrix(path, values, names, cols, np.arange(1, len(values) + 1), "row")
    return _to_trajectory(tab, units, "npy")


def _read_array(path) -> np.ndarray:
    """The file's samples as one float64 matrix ``[N, C]`` (``.npz``: ``[time, q]`` side by side)."""
    with open(path, "rb") as f:
        head = f.read(6)
    if head != b"\x93NUMPY" and head[:4] != b"PK\x03\x04":
        raise TrajectoryFileError(path, "not a NumPy .npy or .npz file (its first bytes are neither the .npy magic "
                                        "nor a zip archive's)")
    try:
        loaded = np.load(path, allow_pickle=False)
    except Exception as e:  # noqa: BLE001 - any unreadable content is the file's fault
        reason = "it holds Python objects, which are not read" if "allow_pickle" in str(e) else str(e)
        raise TrajectoryFileError(path, f"cannot read as .npy/.npz: {reason}") from e
    if isinstance(loaded, np.lib.npyio.NpzFile):
        with loaded:
            missing = [k for k in ("time", "q") if k not in loaded.files]
            if missing:
                raise TrajectoryFileError(
                    path, f"missing array(s) {missing}; expected 'time' [N] and 'q' [N, J]; found {loaded.files}"
                )
            t, q = _numeric(path, loaded["time"], "time"), _numeric(path, loaded["q"], "q")
        q = q[:, None] if q.ndim == 1 else q
        if t.ndim != 1 or q.ndim != 2 or len(t) != len(q):
            raise TrajectoryFileError(path, f"expected 'time' [N] and 'q' [N, J]; got shapes {t.shape} and {q.shape}")
        if not 1 <= q.shape[1] <= panda.NUM_JOINTS:
            raise TrajectoryFileError(path, f"'q' must have 1..{panda.NUM_JOINTS} joint columns, got shape {q.shape}")
        return np.concatenate([t[:, None], q], axis=1)
    return _numeric(path, loaded, "array")


def _numeric(path, a: np.ndarray, what: str) -> np.ndarray:
    if not (np.issubdtype(a.dtype, np.floating) or np.issubdtype(a.dtype, np.integer)):
        raise TrajectoryFileError(path, f"{what} has dtype {a.dtype}, not a real number type")
    return np.asarray(a, dtype=np.float64)


# --------------------------------------------------------------------------------------------------
# MCAP (ROS 2).


def load_mcap(path, topic: str = "/joint_states", units: str = "rad") -> Trajectory:
    """``sensor_msgs/msg/JointState`` messages of ``topic`` in an MCAP file, resampled to 1 kHz.

    Times are the messages' ``header.stamp`` (s + ns); if every stamp is zero, their log times.
    Joints are matched by name (``panda_joint1..7`` or ``joint1..7``, any order, other joints such as
    the fingers ignored). The Panda joints of the first message (1..J, none skipped) must be in every
    message; joints J+1..7 are filled with :data:`xsys_jax.system.model.NOMINAL_POSE`. Messages are taken in
    the order they are stored in the file.

    Args:
      path: the file.
      topic: the JointState topic.
      units: "rad" (the ROS convention) or "deg".

    Returns:
      Trajectory ``q [T, 7]`` float32 (rad) at 1 kHz, ``source="mcap"``, ``name=str(path)``.

    Raises:
      TrajectoryFileError: on any problem (see :func:`load_trajectory`); ``row`` is the 1-based message
        number on the topic, ``column`` the joint name or the time field.
    """
    _check_units(path, units)
    _check_readable(path)
    with open(path, "rb") as f:
        if f.read(len(_MCAP_MAGIC)) != _MCAP_MAGIC:
            raise TrajectoryFileError(path, "not an MCAP file (the first bytes are not the MCAP magic)")
    stamps, log_times, positions, names = _read_joint_states(path, topic)
    stamp_ns = stamps if np.any(stamps != 0) else log_times
    time_column = "header.stamp" if np.any(stamps != 0) else "log_time"
    tab = _Table(
        path=str(path),
        t=(stamp_ns - stamp_ns[0]).astype(np.float64) * 1e-9,
        q=positions,
        rows=np.arange(1, len(positions) + 1),
        row_word="message",
        time_column=time_column,
        joint_columns=names,
        stamp_ns=stamp_ns,
    )
    return _to_trajectory(tab, units, "mcap")


def _records_until_cut(path):
    """The records of an MCAP file in order (chunks opened), ending where a file cut short stops parsing."""
    from mcap.stream_reader import StreamReader

    with open(path, "rb") as f:
        records = iter(StreamReader(f, skip_magic=False).records)
        while True:
            try:
                record = next(records)
            except StopIteration:
                return
            except Exception:  # noqa: BLE001 - the cut: the record it falls in cannot be parsed
                return
            yield record


def _summary(path):
    """The MCAP summary section, or None where there is none to read (e.g. a file cut short)."""
    from mcap.reader import make_reader

    try:
        with open(path, "rb") as f:
            return make_reader(f).get_summary()
    except Exception:  # noqa: BLE001 - the mcap library raises many types for a missing footer
        return None


def joint_state_topics(path) -> list[str]:
    """The topics of an MCAP file that carry ``sensor_msgs/msg/JointState``, in the order of their
    channels: from the summary, or for a file without one, from the channels before its end."""
    from mcap.records import Channel, Schema

    _check_readable(path)
    with open(path, "rb") as f:
        if f.read(len(_MCAP_MAGIC)) != _MCAP_MAGIC:
            raise TrajectoryFileError(path, "not an MCAP file (the first bytes are not the MCAP magic)")
    summary = _summary(path)
    if summary is not None:
        return [c.topic for _, c in sorted(summary.channels.items())
                if summary.schemas.get(c.schema_id) is not None
                and summary.schemas[c.schema_id].name in _JOINT_STATE_SCHEMAS]
    schemas, topics = {}, []
    for record in _records_until_cut(path):
        if isinstance(record, Schema):
            schemas[record.id] = record.name
        elif isinstance(record, Channel) and schemas.get(record.schema_id) in _JOINT_STATE_SCHEMAS:
            topics.append(record.topic)
    return topics


def mcap_cut(path) -> tuple[int, int] | None:
    """None if an MCAP file ends with its closing magic; for a file cut short, ``(bytes it has, messages
    readable before the cut)``."""
    from mcap.records import Message

    size = os.path.getsize(path)
    with open(path, "rb") as f:
        f.seek(max(0, size - len(_MCAP_MAGIC)))
        if f.read() == _MCAP_MAGIC and size > 2 * len(_MCAP_MAGIC):
            return None
    return size, sum(isinstance(r, Message) for r in _records_until_cut(path))


def _read_joint_states(path, topic: str):
    """``(stamp_ns [N] int, log_time_ns [N] int, positions [N, J] float64, joint names [J])``."""
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    cut = mcap_cut(path)
    if cut is not None:
        raise TrajectoryFileError(path, f"truncated: the file ends after {cut[0]} bytes without the MCAP footer; "
                                        f"{cut[1]} messages (all topics) could be read before the cut")

    stamps, log_times, rows = [], [], []
    names: tuple[str, ...] = ()
    topics: list[str] = []
    try:
        with open(path, "rb") as f:
            reader = make_reader(f, decoder_factories=[DecoderFactory()])
            messages = reader.iter_decoded_messages(topics=[topic], log_time_order=False)
            for n, (schema, _, message, msg) in enumerate(messages, start=1):
                if schema is None or schema.name not in _JOINT_STATE_SCHEMAS:
                    got = None if schema is None else schema.name
                    raise TrajectoryFileError(path, f"topic {topic!r} carries {got!r}, not {JOINT_STATE_SCHEMA!r}")
                by_joint = _message_joints(path, n, msg)
                if n == 1:
                    names = _first_message_joints(path, by_joint)
                row = []
                for j, name in enumerate(names, start=1):
                    if j not in by_joint:
                        reason = f"joint {name!r} missing from this message (names {list(msg.name)})"
                        raise TrajectoryFileError(path, reason, n, name, "message")
                    row.append(by_joint[j][1])
                rows.append(row)
                stamps.append(int(msg.header.stamp.sec) * 1_000_000_000 + int(msg.header.stamp.nanosec))
                log_times.append(int(message.log_time))
            if not rows:
                summary = reader.get_summary()
                topics = sorted({c.topic for c in summary.channels.values()}) if summary else []
    except TrajectoryFileError:
        raise
    except Exception as e:  # noqa: BLE001 - the mcap libraries raise many types for a bad file
        raise TrajectoryFileError(path, f"cannot read as a ROS 2 MCAP file: {type(e).__name__}: {e}") from e
    if not rows:
        raise TrajectoryFileError(path, f"no messages on topic {topic!r}; topics in the file: {topics}")
    return (
        np.array(stamps, dtype=np.int64),
        np.array(log_times, dtype=np.int64),
        np.array(rows, dtype=np.float64),
        names,
    )


def _message_joints(path, n: int, msg) -> dict[int, tuple[str, float]]:
    """``Panda joint number -> (name, position)`` of JointState message number ``n``; other joints
    (fingers) are dropped."""
    msg_names, positions = list(msg.name), list(msg.position)
    if len(msg_names) != len(positions):
        raise TrajectoryFileError(
            path, f"{len(msg_names)} names but {len(positions)} positions", n, "position", "message"
        )
    out: dict[int, tuple[str, float]] = {}
    for name, value in zip(msg_names, positions):
        m = _ROS_JOINT_RE.match(name.strip().lower())
        if m is None:
            continue
        j = int(m.group(1))
        if j in out:
            raise TrajectoryFileError(
                path, f"Panda joint {j} listed twice ({out[j][0]!r} and {name!r})", n, name, "message"
            )
        out[j] = (name, float(value))
    return out


def _first_message_joints(path, by_joint: dict[int, tuple[str, float]]) -> tuple[str, ...]:
    """Names, in joint order, of the Panda joints 1..J of the first message."""
    n = max(by_joint, default=0)
    missing = [f"panda_joint{j}" for j in range(1, max(n, 1) + 1) if j not in by_joint]
    if missing:
        raise TrajectoryFileError(
            path,
            f"missing joints {missing}; expected names panda_joint1..panda_joint7 (or joint1..joint7), "
            f"at least joints 1..N with none skipped; found {[v[0] for v in by_joint.values()]}",
            1,
            missing[0],
            "message",
        )
    return tuple(by_joint[j][0] for j in range(1, n + 1))


def write_joint_state_mcap(
    path,
    t: np.ndarray,
    q: np.ndarray,
    names: Sequence[str] | None = None,
    topic: str = "/joint_states",
    header_stamps: bool = True,
) -> None:
    """Write ``sensor_msgs/msg/JointState`` messages to a new MCAP file (ROS 2 profile, CDR).

    Args:
      path: the file to create (replaced atomically: a failed write leaves no partial file).
      t: message times ``[N]`` (s, >= 0); written as ``header.stamp`` and as the log time (ns).
      q: joint positions ``[N, J]`` (rad), column j under ``names[j]``.
      names: J joint names; default ``panda_joint1..panda_jointJ``.
      topic: the topic.
      header_stamps: if False, every ``header.stamp`` is zero (only the log time carries the time).
    """
    write_joint_states_mcap(path, {topic: (t, q)}, names=names, header_stamps=header_stamps)


def write_joint_states_mcap(
    path,
    streams: dict[str, tuple[np.ndarray, np.ndarray]],
    names: Sequence[str] | None = None,
    header_stamps: bool = True,
) -> None:
    """Several JointState streams in one MCAP file: ``streams = {topic: (t [N], q [N, J])}``."""
    from mcap_ros2.writer import Writer

    checked = {}
    for topic, (t, q) in streams.items():
        t = np.asarray(t, dtype=np.float64)
        q = np.asarray(q, dtype=np.float64)
        if q.ndim != 2 or t.shape != (q.shape[0],):
            raise ValueError(f"topic {topic}: expected t [N] and q [N, J], got {t.shape} and {q.shape}")
        joint_names = [f"panda_joint{j}" for j in range(1, q.shape[1] + 1)] if names is None else list(names)
        if len(joint_names) != q.shape[1]:
            raise ValueError(f"topic {topic}: {len(joint_names)} names for {q.shape[1]} joint columns")
        checked[topic] = (np.round(t * 1e9).astype(np.int64), q, joint_names)

    path = Path(path)
    tmp = path.with_name(path.name + ".partial")
    try:
        with open(tmp, "wb") as f:
            writer = Writer(f)
            schema = writer.register_msgdef(JOINT_STATE_SCHEMA, JOINT_STATE_MSGDEF)
            for topic, (stamps_ns, q, joint_names) in checked.items():
                for k in range(len(stamps_ns)):
                    ns = int(stamps_ns[k])
                    sec, nsec = divmod(ns, 1_000_000_000) if header_stamps else (0, 0)
                    msg = {
                        "header": {"stamp": {"sec": sec, "nanosec": nsec}, "frame_id": ""},
                        "name": joint_names,
                        "position": q[k].tolist(),
                        "velocity": [],
                        "effort": [],
                    }
                    writer.write_message(topic, schema, msg, log_time=ns, publish_time=ns, sequence=k)
            writer.finish()
        tmp.replace(path)
    finally:
        if tmp.exists():
            tmp.unlink()


# --------------------------------------------------------------------------------------------------


_LOADERS = {".csv": load_csv, ".npy": load_npy, ".npz": load_npy, ".mcap": load_mcap}


def load_trajectory(path, units: str = "rad", **kw) -> Trajectory:
    """Load a recording by its suffix: ``.csv`` (:func:`load_csv`), ``.npy``/``.npz`` (:func:`load_npy`),
    ``.mcap`` (:func:`load_mcap`); ``kw`` goes to that loader.

    Every loader raises :class:`TrajectoryFileError` (naming file, row and column where they apply),
    before returning anything, for: a missing, unreadable, empty or header-only file; a missing time
    column, missing or duplicate joint columns, a non-numeric cell; NaN or inf; time not strictly
    increasing; fewer than 2 samples; a gap over :data:`MAX_GAP_S`; an angle outside the Panda's
    position limits (with a hint when the values look like degrees); ``units`` not "rad"/"deg".
    """
    suffix = Path(path).suffix.lower()
    loader = _LOADERS.get(suffix)
    if loader is None:
        raise TrajectoryFileError(path, f"unknown file type {suffix!r}; expected one of {sorted(_LOADERS)}")
    return loader(path, units=units, **kw)
