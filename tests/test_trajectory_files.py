"""CSV / NPY / NPZ / MCAP trajectory files: round trips at 250 Hz onto the 1 kHz grid, and every bad file."""

import pickle

import numpy as np
import pytest

from xsys_jax.system import model as panda
from xsys_jax.trajectories.files import (
    JOINT_STATE_MSGDEF,
    JOINT_STATE_SCHEMA,
    TrajectoryFileError,
    load_csv,
    load_mcap,
    load_npy,
    load_trajectory,
    write_joint_state_mcap,
)

RATE_IN = 250.0  # Hz; 4 output slots per input sample
N_IN = 501  # 2 s of samples -> 4 * 500 + 1 = 2001 slots
NOMINAL = panda.NOMINAL_POSE


def sinusoid(n=N_IN, joints=7):
    """``t [n]`` (s) at 250 Hz and ``q [n, joints]`` (rad): 0.3 rad, 0.5 Hz around the nominal pose."""
    t = np.arange(n) / RATE_IN
    phase = 0.4 * np.arange(joints)
    q = NOMINAL[:joints] + 0.3 * np.sin(2 * np.pi * 0.5 * t[:, None] + phase)
    return t, q


def linear_1khz(q):
    """Hand-written linear interpolation of 250 Hz samples ``q [n, J]`` at every ms: slot k lies a
    fraction (k mod 4) / 4 of the way from sample k // 4 to the next. Returns ``[4 (n - 1) + 1, J]``."""
    n = len(q)
    out = []
    for k in range(4 * (n - 1) + 1):
        i, f = divmod(k, 4)
        nxt = q[min(i + 1, n - 1)]
        out.append(q[i] + (f / 4) * (nxt - q[i]))
    return np.array(out)


def full7(q):
    """``q [N, J]`` completed to 7 joints with the nominal pose."""
    out = np.tile(NOMINAL, (len(q), 1))
    out[:, : q.shape[1]] = q
    return out


def write_csv(path, header, rows):
    lines = [",".join(header)] + [",".join(c if isinstance(c, str) else repr(float(c)) for c in r) for r in rows]
    path.write_text("\n".join(lines) + "\n")
    return path


def check_error(info, path, where=None, column=None, contains=()):
    """The error names the file, the row (``where`` such as "line 5") and column, and each phrase."""
    e = info.value
    msg = str(e)
    assert isinstance(e, ValueError)
    assert e.path == str(path)
    assert str(path) in msg
    if where is None:
        assert e.row is None
    else:
        word, row = where.split()
        assert e.row == int(row)
        assert f", {where}" in msg
    assert e.column == column
    if column is not None:
        assert f"column {column!r}" in msg
    for phrase in contains:
        assert phrase in msg, (phrase, msg)
    return e


# --------------------------------------------------------------------------------------------------
# Round trips.


def test_linear_1khz_reference_is_what_we_think():
    q = np.array([[0.0], [0.4], [1.2]])
    np.testing.assert_allclose(linear_1khz(q)[:, 0], [0, 0.1, 0.2, 0.3, 0.4, 0.6, 0.8, 1.0, 1.2])


def test_csv_round_trip_250hz(tmp_path):
    t, q = sinusoid()
    header = ["time", *(f"panda_joint{j}" for j in range(1, 8))]
    path = write_csv(tmp_path / "rec.csv", header, np.column_stack([t, q]))
    traj = load_csv(path)
    assert traj.q.shape == (2001, 7) and traj.q.dtype == np.float32
    assert traj.source == "csv" and traj.name == str(path)
    np.testing.assert_allclose(np.asarray(traj.q), linear_1khz(q), rtol=0, atol=1e-6)


def test_csv_hand_worked_five_joints_rest_nominal(tmp_path):
    # joint1 goes 0 -> 0.4 -> 0.8 in 4 ms steps: 0.1 per ms; joints 2..5 constant.
    path = write_csv(
        tmp_path / "five.csv",
        ["t", "q1", "q2", "q3", "q4", "q5"],
        [[0.0, 0.0, -0.5, 0.1, -1.0, 0.2], [0.004, 0.4, -0.5, 0.1, -1.0, 0.2], [0.008, 0.8, -0.5, 0.1, -1.0, 0.2]],
    )
    q = np.asarray(load_csv(path).q)
    assert q.shape == (9, 7)
    np.testing.assert_allclose(q[:, 0], [0, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8], atol=1e-6)
    np.testing.assert_allclose(q[:, 1:5], np.tile([-0.5, 0.1, -1.0, 0.2], (9, 1)), atol=1e-7)
    np.testing.assert_allclose(q[:, 5:], np.tile(NOMINAL[5:], (9, 1)), atol=1e-7)


def test_csv_time_ms_reordered_columns_and_extra_columns(tmp_path):
    # Columns in any order; an unrelated column is ignored; time in ms; grid starts at the first stamp.
    path = write_csv(
        tmp_path / "ms.csv",
        ["joint2", "note", "time_ms", "joint1"],
        [[-0.2, "a", 1000.0, 0.0], [-0.6, "b", 1004.0, 0.4]],
    )
    q = np.asarray(load_csv(path).q)
    np.testing.assert_allclose(q[:, 0], [0.0, 0.1, 0.2, 0.3, 0.4], atol=1e-6)
    np.testing.assert_allclose(q[:, 1], [-0.2, -0.3, -0.4, -0.5, -0.6], atol=1e-6)
    np.testing.assert_allclose(q[:, 2:], np.tile(NOMINAL[2:], (5, 1)), atol=1e-7)


def test_csv_explicit_joint_columns(tmp_path):
    path = write_csv(tmp_path / "named.csv", ["time", "A1", "A2"], [[0.0, 0.0, 0.3], [0.002, 0.2, 0.1]])
    q = np.asarray(load_csv(path, joints=["A1", "A2"]).q)
    np.testing.assert_allclose(q[:, :2], [[0.0, 0.3], [0.1, 0.2], [0.2, 0.1]], atol=1e-6)
    with pytest.raises(TrajectoryFileError) as info:
        load_csv(path, joints=["A1", "A1"])
    check_error(info, path, "line 1", "A1", contains=["given twice"])


def test_npy_round_trip_250hz(tmp_path):
    t, q = sinusoid()
    path = tmp_path / "rec.npy"
    np.save(path, np.column_stack([t, q]))
    traj = load_npy(path)
    assert traj.source == "npy" and traj.name == str(path) and traj.q.dtype == np.float32
    np.testing.assert_allclose(np.asarray(traj.q), linear_1khz(q), rtol=0, atol=1e-6)


def test_npz_round_trip_five_joints(tmp_path):
    t, q = sinusoid(joints=5)
    path = tmp_path / "rec.npz"
    np.savez(path, time=t, q=q)
    traj = load_npy(path)
    assert traj.q.shape == (2001, 7) and traj.source == "npy"
    np.testing.assert_allclose(np.asarray(traj.q), full7(linear_1khz(q)), rtol=0, atol=1e-6)


def test_npy_columns_argument(tmp_path):
    path = tmp_path / "cols.npy"
    np.save(path, np.array([[0.1, 0.0, 99.0], [0.5, 2.0, 99.0]]))  # joint1, time_ms, ignored
    q = np.asarray(load_npy(path, columns=["joint1", "time_ms", "temperature"]).q)
    np.testing.assert_allclose(q[:, 0], [0.1, 0.3, 0.5], atol=1e-6)


def test_mcap_round_trip_250hz(tmp_path):
    t, q = sinusoid()
    path = tmp_path / "rec.mcap"
    write_joint_state_mcap(path, 1.7e9 + t, q)  # stamps at a realistic epoch
    traj = load_mcap(path)
    assert traj.q.shape == (2001, 7) and traj.source == "mcap" and traj.name == str(path)
    np.testing.assert_allclose(np.asarray(traj.q), linear_1khz(q), rtol=0, atol=1e-6)


def test_mcap_shuffled_joint_order_and_fingers_ignored(tmp_path):
    t, q = sinusoid(n=41)
    order = [6, 2, 0, 4, 1, 5, 3]
    names = [f"panda_joint{j + 1}" for j in order] + ["panda_finger_joint1"]
    data = np.column_stack([q[:, order], np.full(len(t), 0.04)])
    path = tmp_path / "shuffled.mcap"
    write_joint_state_mcap(path, t, data, names=names)
    np.testing.assert_allclose(np.asarray(load_mcap(path).q), linear_1khz(q), rtol=0, atol=1e-6)


def test_mcap_joint_names_without_prefix_and_log_time_fallback(tmp_path):
    # Header stamps all zero: the log times (written from t) give the time.
    t, q = sinusoid(n=41, joints=3)
    path = tmp_path / "logtime.mcap"
    write_joint_state_mcap(path, t, q, names=["joint1", "joint2", "joint3"], topic="/arm/js", header_stamps=False)
    traj = load_mcap(path, topic="/arm/js")
    np.testing.assert_allclose(np.asarray(traj.q), full7(linear_1khz(q)), rtol=0, atol=1e-6)


@pytest.mark.parametrize("fmt", ["csv", "npy", "mcap"])
def test_degrees_with_units_deg_equal_radians(tmp_path, fmt):
    t, q = sinusoid(n=41)
    paths = []
    for tag, values in (("rad", q), ("deg", np.rad2deg(q))):
        path = tmp_path / f"{tag}.{fmt}"
        if fmt == "csv":
            write_csv(path, ["time", *panda.JOINT_NAMES], np.column_stack([t, values]))
        elif fmt == "npy":
            np.save(path, np.column_stack([t, values]))
        else:
            write_joint_state_mcap(path, t, values)
        paths.append(path)
    rad = np.asarray(load_trajectory(paths[0]).q)
    deg = np.asarray(load_trajectory(paths[1], units="deg").q)
    np.testing.assert_allclose(deg, rad, rtol=0, atol=1e-6)
    np.testing.assert_allclose(rad, linear_1khz(q), rtol=0, atol=1e-6)


def test_load_trajectory_dispatch(tmp_path):
    t, q = sinusoid(n=9, joints=2)
    write_csv(tmp_path / "a.CSV", ["time", "joint1", "joint2"], np.column_stack([t, q]))
    np.save(tmp_path / "a.npy", np.column_stack([t, q]))
    np.savez(tmp_path / "a.npz", time=t, q=q)
    write_joint_state_mcap(tmp_path / "a.mcap", t, q)
    want = full7(linear_1khz(q))
    for name, source in (("a.CSV", "csv"), ("a.npy", "npy"), ("a.npz", "npy"), ("a.mcap", "mcap")):
        traj = load_trajectory(tmp_path / name)
        assert traj.source == source
        np.testing.assert_allclose(np.asarray(traj.q), want, rtol=0, atol=1e-6)


# --------------------------------------------------------------------------------------------------
# Bad files: CSV.

GOOD_ROWS = [[0.0, 0.1, -0.5, 0.0], [0.004, 0.2, -0.5, 0.0], [0.008, 0.3, -0.5, 0.0], [0.012, 0.4, -0.5, 0.0]]
HEADER = ["time", "joint1", "joint2", "joint3"]


def bad_csv(tmp_path, rows=GOOD_ROWS, header=HEADER, name="bad.csv"):
    return write_csv(tmp_path / name, header, rows)


def test_error_is_picklable_with_attributes():
    e = TrajectoryFileError("x.csv", "bad", 3, "joint2", "line")
    e2 = pickle.loads(pickle.dumps(e))
    assert (str(e2), e2.path, e2.row, e2.column) == ("x.csv, line 3, column 'joint2': bad", "x.csv", 3, "joint2")


@pytest.mark.parametrize("suffix", [".csv", ".npy", ".npz", ".mcap"])
def test_missing_file(tmp_path, suffix):
    path = tmp_path / f"nope{suffix}"
    with pytest.raises(TrajectoryFileError) as info:
        load_trajectory(path)
    check_error(info, path, contains=["file not found"])


def test_directory_is_not_a_file(tmp_path):
    path = tmp_path / "dir.csv"
    path.mkdir()
    with pytest.raises(TrajectoryFileError) as info:
        load_csv(path)
    check_error(info, path, contains=["not a regular file"])


@pytest.mark.parametrize("text", ["", "\n\n  \n"])
def test_empty_csv(tmp_path, text):
    path = tmp_path / "empty.csv"
    path.write_text(text)
    with pytest.raises(TrajectoryFileError) as info:
        load_csv(path)
    check_error(info, path, contains=["empty"])


def test_header_only_csv(tmp_path):
    path = bad_csv(tmp_path, rows=[])
    with pytest.raises(TrajectoryFileError) as info:
        load_csv(path)
    check_error(info, path, "line 1", contains=["header only"])


def test_not_utf8_csv(tmp_path):
    path = tmp_path / "binary.csv"
    path.write_bytes(b"\xff\xfe\x00\x81\x00time")
    with pytest.raises(TrajectoryFileError) as info:
        load_csv(path)
    check_error(info, path, contains=["cannot read"])


def test_missing_time_column(tmp_path):
    path = bad_csv(tmp_path, header=["stamp", "joint1", "joint2", "joint3"])
    with pytest.raises(TrajectoryFileError) as info:
        load_csv(path)
    check_error(
        info, path, "line 1", "time", contains=["missing time column", "expected", "found columns ['stamp', 'joint1'"]
    )


def test_missing_joint_column_in_the_middle(tmp_path):
    path = bad_csv(tmp_path, header=["time", "joint1", "joint2", "joint4"])
    with pytest.raises(TrajectoryFileError) as info:
        load_csv(path)
    check_error(
        info, path, "line 1", "joint3",
        contains=[
            "missing joint columns ['joint3']",
            "joint1..joint7",
            "found columns ['time', 'joint1', 'joint2', 'joint4']",
        ],
    )


def test_no_joint_columns(tmp_path):
    path = bad_csv(tmp_path, header=["time", "x", "y", "z"])
    with pytest.raises(TrajectoryFileError) as info:
        load_csv(path)
    check_error(info, path, "line 1", "joint1", contains=["missing joint columns ['joint1']"])


def test_explicit_joint_column_absent(tmp_path):
    path = bad_csv(tmp_path)
    with pytest.raises(TrajectoryFileError) as info:
        load_csv(path, joints=["joint1", "A2"])
    check_error(info, path, "line 1", "A2", contains=["missing joint column 'A2'"])


@pytest.mark.parametrize(
    "header, column, phrase",
    [
        (["time", "joint1", "joint2", "joint2"], "joint2", "is both column 3 and column 4"),
        (["time", "joint1", "q1", "joint2"], "q1", "'joint1' and 'q1' are both Panda joint 1"),
        (["time", "t", "joint1", "joint2"], "t", "'time' and 't' are both time columns"),
    ],
)
def test_duplicate_columns(tmp_path, header, column, phrase):
    path = bad_csv(tmp_path, header=header)
    with pytest.raises(TrajectoryFileError) as info:
        load_csv(path)
    check_error(info, path, "line 1", column, contains=["duplicate", phrase])


@pytest.mark.parametrize("cell, shown", [("abc", "'abc'"), ("", "''"), ("0.1.2", "'0.1.2'")])
def test_non_numeric_cell(tmp_path, cell, shown):
    rows = [list(r) for r in GOOD_ROWS]
    rows[2][2] = cell  # data row 3 = line 4, column joint2
    path = bad_csv(tmp_path, rows=rows)
    with pytest.raises(TrajectoryFileError) as info:
        load_csv(path)
    check_error(info, path, "line 4", "joint2", contains=[f"cell {shown} is not a number"])


def test_line_numbers_count_comments_and_blank_lines(tmp_path):
    path = tmp_path / "commented.csv"
    path.write_text("# recorded on the bench\ntime,joint1\n0.0,0.1\n\n0.004,oops\n")
    with pytest.raises(TrajectoryFileError) as info:
        load_csv(path)
    check_error(info, path, "line 5", "joint1", contains=["'oops'"])


def test_wrong_number_of_fields(tmp_path):
    path = tmp_path / "ragged.csv"
    path.write_text("time,joint1,joint2\n0.0,0.1,0.2\n0.004,0.1\n")
    with pytest.raises(TrajectoryFileError) as info:
        load_csv(path)
    check_error(info, path, "line 3", contains=["2 fields, but the header has 3"])


@pytest.mark.parametrize(
    "row, col, value, column, shown",
    [(3, 3, "nan", "joint3", "nan"), (1, 1, "inf", "joint1", "inf"), (2, 0, "NaN", "time", "nan")],
)
def test_nan_and_inf(tmp_path, row, col, value, column, shown):
    rows = [list(r) for r in GOOD_ROWS]
    rows[row][col] = value
    path = bad_csv(tmp_path, rows=rows)
    with pytest.raises(TrajectoryFileError) as info:
        load_csv(path)
    check_error(info, path, f"line {row + 2}", column, contains=[f"value {shown} is not a finite number"])


def test_first_nan_in_reading_order(tmp_path):
    rows = [list(r) for r in GOOD_ROWS]
    rows[3][1] = "nan"  # line 5, joint1
    rows[2][3] = "nan"  # line 4, joint3 -> reported (earlier row)
    path = bad_csv(tmp_path, rows=rows)
    with pytest.raises(TrajectoryFileError) as info:
        load_csv(path)
    check_error(info, path, "line 4", "joint3")


@pytest.mark.parametrize("t2, shown", [(0.004, "0.004 s"), (0.002, "0.002 s")])
def test_time_not_strictly_increasing(tmp_path, t2, shown):
    rows = [list(r) for r in GOOD_ROWS]
    rows[2][0] = t2  # line 4 after 0.004 s on line 3
    path = bad_csv(tmp_path, rows=rows)
    with pytest.raises(TrajectoryFileError) as info:
        load_csv(path)
    check_error(
        info, path, "line 4", "time",
        contains=[f"not strictly increasing: {shown} is not after the previous sample's 0.004 s (line 3)"],
    )


def test_single_sample(tmp_path):
    path = bad_csv(tmp_path, rows=GOOD_ROWS[:1])
    with pytest.raises(TrajectoryFileError) as info:
        load_csv(path)
    check_error(info, path, "line 2", contains=["only 1 sample", "at least 2"])


def test_gap_over_one_second(tmp_path):
    rows = [list(r) for r in GOOD_ROWS]
    rows[2][0], rows[3][0] = 1.504, 1.508  # 0.004 s (line 3) -> 1.504 s (line 4)
    path = bad_csv(tmp_path, rows=rows)
    with pytest.raises(TrajectoryFileError) as info:
        load_csv(path)
    check_error(info, path, "line 4", "time", contains=["gap of 1.5 s between lines 3 and 4", "0.004 s -> 1.504 s"])


def test_gap_of_exactly_one_second_is_fine(tmp_path):
    path = write_csv(tmp_path / "slow.csv", ["time", "joint1"], [[0.0, 0.0], [1.0, 1.0]])
    q = np.asarray(load_csv(path).q)
    assert q.shape == (1001, 7)
    np.testing.assert_allclose(q[500, 0], 0.5, atol=1e-6)


def test_out_of_limits_radians(tmp_path):
    rows = [list(r) for r in GOOD_ROWS]
    header = ["time", "joint1", "joint2", "joint3", "joint4"]
    rows = [r + [-1.0] for r in rows]
    rows[1][4] = 0.5  # joint4 upper limit is -0.0698 rad; line 3
    path = bad_csv(tmp_path, rows=rows, header=header)
    with pytest.raises(TrajectoryFileError) as info:
        load_csv(path)
    want = "0.5 rad is above the upper limit -0.0698 rad of Panda joint 4"
    e = check_error(info, path, "line 3", "joint4", contains=[want])
    assert "degrees" not in str(e)


def test_out_of_limits_below_lower_within_tolerance_accepted(tmp_path):
    lo = panda.limits().q_min[0]
    ok = write_csv(tmp_path / "edge.csv", ["time", "joint1"], [[0.0, lo - 5e-7], [0.001, 0.0]])
    np.testing.assert_allclose(np.asarray(load_csv(ok).q)[0, 0], lo - 5e-7, atol=1e-6)
    bad = write_csv(tmp_path / "over.csv", ["time", "joint1"], [[0.0, 0.0], [0.001, lo - 1e-5]])
    with pytest.raises(TrajectoryFileError) as info:
        load_csv(bad)
    check_error(info, bad, "line 3", "joint1", contains=["below the lower limit -2.8973 rad"])


def test_degrees_given_as_radians(tmp_path):
    t, q = sinusoid(n=5, joints=4)
    header = ["time", "joint1", "joint2", "joint3", "joint4"]
    path = write_csv(tmp_path / "deg.csv", header, np.column_stack([t, np.rad2deg(q)]))
    with pytest.raises(TrajectoryFileError) as info:
        load_csv(path)
    # Row 1: joint1 = 0.3 sin(0) = 0 deg is fine, joint2 = -45 + 17.2 sin(0.4) deg is the first violation.
    hint = "looks like degrees; pass units='deg'"
    check_error(info, path, "line 2", "joint2", contains=["below the lower limit -1.7628 rad", hint])


def test_degrees_hint_from_magnitude(tmp_path):
    # 50 deg on joint4 is out of range even in radians, but |values| > 2 pi still says degrees.
    header = ["time", "joint1", "joint2", "joint3", "joint4"]
    path = write_csv(tmp_path / "deg2.csv", header, [[0.0, 0, 0, 0, -90.0], [0.01, 90.0, 0, 0, 50.0]])
    with pytest.raises(TrajectoryFileError) as info:
        load_csv(path)
    want = "-90 rad is below the lower limit -3.0718 rad"
    check_error(info, path, "line 2", "joint4", contains=[want, "looks like degrees"])


def test_out_of_limits_in_degrees_mode(tmp_path):
    path = write_csv(tmp_path / "deg3.csv", ["time", "joint1"], [[0.0, 10.0], [0.01, 170.0]])
    with pytest.raises(TrajectoryFileError) as info:
        load_csv(path, units="deg")
    want = "170 deg (2.96706 rad) is above the upper limit 2.8973 rad (166.003 deg)"
    e = check_error(info, path, "line 3", "joint1", contains=[want])
    assert "looks like degrees" not in str(e)


@pytest.mark.parametrize("suffix", [".csv", ".npy", ".mcap"])
def test_bad_units(tmp_path, suffix):
    path = tmp_path / f"any{suffix}"
    with pytest.raises(TrajectoryFileError) as info:
        load_trajectory(path, units="grad")
    check_error(info, path, contains=["units must be 'rad' or 'deg', got 'grad'"])


def test_unknown_suffix(tmp_path):
    path = tmp_path / "rec.bag"
    path.write_bytes(b"x")
    with pytest.raises(TrajectoryFileError) as info:
        load_trajectory(path)
    check_error(info, path, contains=["unknown file type '.bag'", "'.csv'", "'.mcap'"])


# --------------------------------------------------------------------------------------------------
# Bad files: NPY / NPZ.


def test_npy_nan_names_row_and_column(tmp_path):
    a = np.column_stack(sinusoid(n=6, joints=3))
    a[2, 2] = np.nan  # row 3, joint2
    path = tmp_path / "nan.npy"
    np.save(path, a)
    with pytest.raises(TrajectoryFileError) as info:
        load_npy(path)
    check_error(info, path, "row 3", "joint2", contains=["not a finite number"])


def test_npy_time_not_increasing(tmp_path):
    a = np.column_stack(sinusoid(n=6, joints=2))
    a[4, 0] = a[2, 0]  # row 5 goes back to 0.008 s after 0.012 s
    path = tmp_path / "back.npy"
    np.save(path, a)
    with pytest.raises(TrajectoryFileError) as info:
        load_npy(path)
    check_error(info, path, "row 5", "time", contains=["0.008 s is not after the previous sample's 0.012 s (row 4)"])


def test_npy_out_of_limits(tmp_path):
    a = np.column_stack(sinusoid(n=6, joints=6))
    a[3, 6] = -0.5  # joint6 lower limit -0.0175 rad, row 4
    path = tmp_path / "lim.npy"
    np.save(path, a)
    with pytest.raises(TrajectoryFileError) as info:
        load_npy(path)
    want = "-0.5 rad is below the lower limit -0.0175 rad of Panda joint 6"
    check_error(info, path, "row 4", "joint6", contains=[want])


@pytest.mark.parametrize(
    "array, phrase",
    [
        (np.arange(5.0), "shape (5,)"),
        (np.zeros((4, 9)), "expected 2..8 columns"),
        (np.zeros((4, 1)), "expected 2..8 columns"),
        (np.array([["0", "1"], ["2", "3"]]), "dtype <U1"),
    ],
)
def test_npy_wrong_shape_or_dtype(tmp_path, array, phrase):
    path = tmp_path / "shape.npy"
    np.save(path, array)
    with pytest.raises(TrajectoryFileError) as info:
        load_npy(path)
    check_error(info, path, contains=[phrase])


def test_npy_single_row(tmp_path):
    path = tmp_path / "one.npy"
    np.save(path, np.array([[0.0, 0.1]]))
    with pytest.raises(TrajectoryFileError) as info:
        load_npy(path)
    check_error(info, path, "row 1", contains=["only 1 sample"])


def test_npy_garbage_and_empty(tmp_path):
    path = tmp_path / "junk.npy"
    path.write_bytes(b"not numpy at all")
    with pytest.raises(TrajectoryFileError) as info:
        load_npy(path)
    check_error(info, path, contains=["not a NumPy .npy or .npz file"])
    empty = tmp_path / "empty.npy"
    empty.write_bytes(b"")
    with pytest.raises(TrajectoryFileError) as info:
        load_npy(empty)
    check_error(info, empty, contains=["file is empty"])


def test_npz_missing_array_and_length_mismatch(tmp_path):
    path = tmp_path / "noq.npz"
    np.savez(path, time=np.arange(3.0), angles=np.zeros((3, 2)))
    with pytest.raises(TrajectoryFileError) as info:
        load_npy(path)
    check_error(info, path, contains=["missing array(s) ['q']", "found ['time', 'angles']"])
    path2 = tmp_path / "short.npz"
    np.savez(path2, time=np.arange(3.0), q=np.zeros((4, 2)))
    with pytest.raises(TrajectoryFileError) as info:
        load_npy(path2)
    check_error(info, path2, contains=["got shapes (3,) and (4, 2)"])


def test_npz_gap(tmp_path):
    path = tmp_path / "gap.npz"
    np.savez(path, time=np.array([0.0, 0.5, 2.0]), q=np.zeros((3, 1)))
    with pytest.raises(TrajectoryFileError) as info:
        load_npy(path)
    check_error(info, path, "row 3", "time", contains=["gap of 1.5 s between rows 2 and 3"])


# --------------------------------------------------------------------------------------------------
# Bad files: MCAP.


def write_raw_joint_states(path, messages, topic="/joint_states"):
    """Messages given as ``(t_s, names, positions)``, written verbatim."""
    from mcap_ros2.writer import Writer

    with open(path, "wb") as f:
        w = Writer(f)
        schema = w.register_msgdef(JOINT_STATE_SCHEMA, JOINT_STATE_MSGDEF)
        for t, names, pos in messages:
            ns = round(t * 1e9)
            msg = {"header": {"stamp": {"sec": ns // 10**9, "nanosec": ns % 10**9}, "frame_id": ""},
                   "name": list(names), "position": list(pos), "velocity": [], "effort": []}
            w.write_message(topic, schema, msg, log_time=ns)
        w.finish()
    return path


def test_mcap_message_missing_a_joint(tmp_path):
    names = ["panda_joint1", "panda_joint2", "panda_joint3"]
    msgs = [(0.0, names, [0.0, 0.0, 0.0]), (0.004, names, [0.1, 0.0, 0.0]),
            (0.008, ["panda_joint3", "panda_joint1"], [0.0, 0.2]), (0.012, names, [0.3, 0.0, 0.0])]
    path = write_raw_joint_states(tmp_path / "missing.mcap", msgs)
    with pytest.raises(TrajectoryFileError) as info:
        load_mcap(path)
    check_error(info, path, "message 3", "panda_joint2", contains=["missing from this message"])


def test_mcap_first_message_skips_a_joint(tmp_path):
    msgs = [(0.0, ["panda_joint1", "panda_joint3"], [0.0, 0.0]), (0.004, ["panda_joint1", "panda_joint3"], [0.0, 0.0])]
    path = write_raw_joint_states(tmp_path / "skip.mcap", msgs)
    with pytest.raises(TrajectoryFileError) as info:
        load_mcap(path)
    check_error(info, path, "message 1", "panda_joint2", contains=["missing joints ['panda_joint2']"])


def test_mcap_names_positions_mismatch_and_duplicate(tmp_path):
    n = ["panda_joint1", "panda_joint2"]
    path = write_raw_joint_states(tmp_path / "len.mcap", [(0.0, n, [0.0, 0.0]), (0.004, n, [0.0])])
    with pytest.raises(TrajectoryFileError) as info:
        load_mcap(path)
    check_error(info, path, "message 2", "position", contains=["2 names but 1 positions"])
    path = write_raw_joint_states(tmp_path / "dup.mcap", [(0.0, ["panda_joint1", "joint1"], [0.0, 0.0])])
    with pytest.raises(TrajectoryFileError) as info:
        load_mcap(path)
    check_error(info, path, "message 1", "joint1", contains=["Panda joint 1 listed twice"])


def test_mcap_nan_and_limits_name_message_and_joint(tmp_path):
    t, q = sinusoid(n=5, joints=3)
    q[1, 2] = np.nan
    path = tmp_path / "nan.mcap"
    write_joint_state_mcap(path, t, q)
    with pytest.raises(TrajectoryFileError) as info:
        load_mcap(path)
    check_error(info, path, "message 2", "panda_joint3", contains=["not a finite number"])
    q[1, 2] = 3.0  # joint3 upper limit 2.8973
    write_joint_state_mcap(path, t, q)
    with pytest.raises(TrajectoryFileError) as info:
        load_mcap(path)
    check_error(info, path, "message 2", "panda_joint3", contains=["3 rad is above the upper limit 2.8973 rad"])


def test_mcap_stamps_not_increasing(tmp_path):
    n = ["panda_joint1"]
    msgs = [(100.0, n, [0.0]), (100.25, n, [0.0]), (100.25, n, [0.0])]
    path = write_raw_joint_states(tmp_path / "same.mcap", msgs)
    with pytest.raises(TrajectoryFileError) as info:
        load_mcap(path)
    check_error(info, path, "message 3", "header.stamp",
                contains=["100.250000000 s is not after the previous sample's 100.250000000 s (message 2)"])


def test_mcap_wrong_topic_and_single_message(tmp_path):
    t, q = sinusoid(n=3, joints=7)
    path = tmp_path / "topic.mcap"
    write_joint_state_mcap(path, t, q, topic="/franka/joint_states")
    with pytest.raises(TrajectoryFileError) as info:
        load_mcap(path)
    check_error(info, path, contains=["no messages on topic '/joint_states'", "['/franka/joint_states']"])
    write_joint_state_mcap(path, t[:1], q[:1])
    with pytest.raises(TrajectoryFileError) as info:
        load_mcap(path)
    check_error(info, path, "message 1", contains=["only 1 sample"])


def test_mcap_garbage_and_truncated(tmp_path):
    path = tmp_path / "junk.mcap"
    path.write_bytes(b"this is not an mcap file")
    with pytest.raises(TrajectoryFileError) as info:
        load_mcap(path)
    check_error(info, path, contains=["not an MCAP file"])
    good = tmp_path / "good.mcap"
    write_joint_state_mcap(good, *sinusoid(n=20))
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(good.read_bytes()[:60])
    with pytest.raises(TrajectoryFileError) as info:
        load_mcap(cut)
    check_error(info, cut, contains=["truncated: the file ends after 60 bytes"])
