"""The shipped human recordings: CSV parser, retargeting, 1 kHz recordings, episodes, split."""

from __future__ import annotations

from importlib import resources
from pathlib import Path

import numpy as np
import pytest

from xsys_jax.system import model as panda
from xsys_jax.trajectories import human
from xsys_jax.trajectories.types import limit_violations

SOURCE_DIR = Path(__file__).resolve().parents[1] / "../shared/data/human_arm_adl"
HEADER = (
    "Finger Velocity,Scap_X,Scap_Y,Scap_Z,Shoulder horiz abd-adduction,Shoulder flexion-extension,"
    "Shoulder internal-external rotation,elbow flexion-extension,forearm pronation-supination,"
    "wrist flexion-extension,wrist radial-ulnar deviation"
)


def _recording(p) -> np.ndarray:
    return np.asarray(human.participant_trajectory(p).q, dtype=np.float64)


@pytest.fixture(scope="module")
def recordings() -> dict[str, np.ndarray]:
    return {p: _recording(p) for p in human.participants()}


# --- the packed data ----------------------------------------------------------------------------


def test_npz_contents():
    path = resources.files("xsys_jax").joinpath("data/human_arm_adl.npz")
    assert path.is_file() and Path(str(path)).stat().st_size < 5 * 2**20
    for name in ("LICENSE", "SOURCE.md"):
        assert resources.files("xsys_jax").joinpath(f"data/{name}").is_file()
    d = human._data()
    assert d["angles_deg"].dtype == np.float32 and d["angles_deg"].shape[1] == 5
    assert tuple(d["columns"].tolist()) == human.ADL_COLUMNS
    off = d["trial_offsets"]
    assert off[0] == 0 and off[-1] == len(d["angles_deg"]) and np.all(np.diff(off) >= 2)
    assert len(d["participant"]) == len(d["trial_name"]) == len(off) - 1
    assert human.participants() == [f"ADL{i:03d}" for i in range(1, 17)]
    assert all(np.sum(d["participant"] == p) >= 40 for p in human.participants())
    assert np.all(np.isfinite(d["angles_deg"]))


@pytest.mark.skipif(not SOURCE_DIR.is_dir(), reason="original CSVs not present")
def test_npz_matches_source_csv():
    d = human._data()
    off = d["trial_offsets"]
    for k in (0, 123, len(off) - 2):
        name = str(d["trial_name"][k])
        a = human.load_adl_csv(SOURCE_DIR / name[:6] / f"{name}angles.csv")
        np.testing.assert_array_equal(a, d["angles_deg"][off[k] : off[k + 1]])


# --- retargeting --------------------------------------------------------------------------------


def test_retarget_hand_worked():
    # Reference posture except a straight elbow: q4 = -135 deg - 0.45 * (0 - 80) deg = -99 deg.
    a = np.array([-14.0, -15.0, -4.0, 0.0, -10.0])
    want = np.deg2rad([0.0, -45.0, 0.0, -99.0, 0.0, 90.0, 45.0])
    np.testing.assert_allclose(human.retarget(a), want, atol=1e-12)
    # 0.75*(6+14) = 15; -45 + 0.55*(25+15) = -23; 0.8*(36+4) = 32; -135 - 0.45*(95-80) = -141.75; 0.5*(30+10) = 20.
    b = np.array([6.0, 25.0, 36.0, 95.0, 30.0])
    want_b = np.deg2rad([15.0, -23.0, 32.0, -141.75, 20.0, 90.0, 45.0])
    np.testing.assert_allclose(human.retarget(b), want_b, atol=1e-12)
    np.testing.assert_allclose(human.retarget(np.stack([a, b])), np.stack([want, want_b]), atol=1e-12)
    assert human.retarget(np.zeros((3, 4, 5))).shape == (3, 4, 7)
    with pytest.raises(ValueError, match="5"):
        human.retarget(np.zeros((3, 4)))


def test_more_elbow_flexion_lowers_joint4():
    q = human.retarget(np.array([[0, 0, 0, e, 0] for e in (-7.0, 0.0, 90.0, 154.0)]))
    assert np.all(np.diff(q[:, 3]) < 0)
    # the median flexion (80 deg) is the ready pose's elbow, -3pi/4
    np.testing.assert_allclose(human.retarget(np.array([0, 0, 0, 80.0, 0]))[3], -0.75 * np.pi, atol=1e-12)


# --- recordings ---------------------------------------------------------------------------------


def test_all_recordings_within_limits(recordings):
    lim = panda.limits()
    for p, q in recordings.items():
        assert q.shape[1] == 7
        rows, _ = limit_violations(q)
        assert rows.size == 0, p
        # The margin the retargeting promises.
        assert np.all(q >= lim.q_min + 0.05) and np.all(q <= lim.q_max - 0.05), p
        speed = np.abs(np.diff(q, axis=0)) * 1000.0
        assert np.all(speed <= lim.qd_max), (p, speed.max(axis=0))


def test_recording_metadata():
    t = human.participant_trajectory(3)
    assert t.source == "human" and t.name == "ADL003"
    assert human.participant_trajectory("adl003").num_slots == t.num_slots
    assert 100.0 < t.duration_s < 300.0


def test_junctions_continuous(recordings):
    lim = panda.limits()
    for p, q in recordings.items():
        spans = human.trial_spans(p)
        step = np.abs(np.diff(q, axis=0))  # step[k] = |q[k+1] - q[k]|
        inside = np.zeros(len(step), bool)
        for _, a, b in spans:
            inside[a : b - 1] = True
        junction = np.array([i for (_, _, b), (_, a, _) in zip(spans, spans[1:]) for i in (b - 1, a - 1)])
        assert spans[0][1] == 0 and spans[-1][2] == len(q)
        assert np.all(step[junction].max(axis=0) <= 2.0 * step[inside].max(axis=0) + 1e-7), p
        for (_, _, b), (_, a, _) in zip(spans, spans[1:]):
            assert a - b + 1 >= 300  # transition of at least 0.3 s
            bridge = step[b - 1 : a]
            # 50 % of the limit while bridging; the first and last steps touch the trials (1 % slack)
            assert np.all(bridge.max(axis=0) * 1000.0 <= 0.505 * lim.qd_max), p


def test_upsampling_keeps_100hz_samples():
    d = human._data()
    off = d["trial_offsets"]
    for p in ("ADL001", "ADL014"):
        q = _recording(p)
        ks = np.nonzero(d["participant"] == p)[0]
        for k, (name, a, b) in zip(ks, human.trial_spans(p)):
            assert name == d["trial_name"][k]
            src = human.retarget(d["angles_deg"][off[k] : off[k + 1]])
            assert b - a == 10 * (len(src) - 1) + 1
            np.testing.assert_allclose(q[a:b:10], src, atol=1e-6, rtol=0)


def test_upsample_exact_at_samples():
    rng = np.random.default_rng(0)
    x = np.cumsum(rng.normal(size=(50, 3)), axis=0)
    y = human.upsample(x)
    assert y.shape == (491, 3)
    np.testing.assert_allclose(y[::10], x, atol=1e-12)


def test_min_jerk_transition():
    a, b = np.zeros(7), np.array([1.0, -0.5, 0, 0, 0, 0, 0])
    n = human.transition_slots(a, b)
    assert n == int(np.ceil(1000 * 1.875 * 1.0 / (0.5 * 2.175)))
    assert human.transition_slots(a, a + 1e-3) == 300
    x = human.min_jerk_transition(a, b, n)
    assert x.shape == (n - 1, 7)
    np.testing.assert_allclose(x + x[::-1], np.broadcast_to(a + b, x.shape), atol=1e-12)  # s(1-u) = 1 - s(u)
    assert np.all(np.diff(x[:, 0]) > 0)
    full = np.concatenate([a[None], x, b[None]])
    assert np.all(np.abs(np.diff(full, axis=0)).max(axis=0) * 1000 <= 0.5 * panda.limits().qd_max)


# --- episodes -----------------------------------------------------------------------------------


def test_human_episodes_windows():
    n, stride = 5000, 2500
    ep = human.human_episodes(n, participants=[1, "ADL002"], stride=stride)
    starts = human.episode_starts(n, participants=[1, "ADL002"], stride=stride)
    q = np.asarray(ep.q)
    assert q.shape == (len(starts), n, 7) and q.dtype == np.float32 and ep.source == "human"
    recs = {p: _recording(p) for p in ("ADL001", "ADL002")}
    assert sum(p == "ADL001" for p, _ in starts) == (len(recs["ADL001"]) - n) // stride + 1
    for b, (p, s) in enumerate(starts):
        np.testing.assert_array_equal(q[b], recs[p][s : s + n])
    default = human.human_episodes(n, participants=[1])
    assert default.q.shape == (len(recs["ADL001"]) // n, n, 7)


def test_human_episodes_tiles_short_recordings():
    rec = _recording(4)
    extra = 1500
    ep = human.human_episodes(len(rec) + extra, participants=[4])
    q = np.asarray(ep.q, dtype=np.float64)
    assert q.shape == (1, len(rec) + extra, 7)
    np.testing.assert_array_equal(q[0, : len(rec)], rec)
    np.testing.assert_array_equal(q[0, len(rec) :], rec[-2 : -2 - extra : -1])
    assert np.all(np.abs(np.diff(q[0], axis=0)) * 1000 <= panda.limits().qd_max)


def test_tile_back_and_forth():
    x = np.arange(4.0)[:, None]
    np.testing.assert_array_equal(human.tile_back_and_forth(x, 11)[:, 0], [0, 1, 2, 3, 2, 1, 0, 1, 2, 3, 2])
    np.testing.assert_array_equal(human.tile_back_and_forth(x, 3), x[:3])


def test_episode_argument_errors():
    with pytest.raises(ValueError, match="num_slots"):
        human.human_episodes(0, participants=[1])
    with pytest.raises(ValueError, match="unknown participant"):
        human.human_episodes(10, participants=[99])


# --- participants -------------------------------------------------------------------------------


def test_participant_ids():
    assert human.participant_id(3) == human.participant_id("3") == human.participant_id("adl003") == "ADL003"
    with pytest.raises(ValueError, match="ADL001..ADL016"):
        human.participant_id("ADL017")
    assert [t.name for t in human.human_trajectories([2, 5])] == ["ADL002", "ADL005"]


def test_split_deterministic_and_disjoint():
    train, test = human.split_participants()
    assert (train, test) == human.split_participants(0.25, 0)
    assert len(test) == 4 and len(train) == 12
    assert not set(train) & set(test) and sorted(train + test) == human.participants()
    splits = {tuple(human.split_participants(0.25, s)[1]) for s in range(5)}
    assert len(splits) > 1
    with pytest.raises(ValueError):
        human.split_participants(0.0)


# --- the CSV parser -----------------------------------------------------------------------------


def _write(tmp_path: Path, rows: list[str], name: str = "bad.csv") -> Path:
    path = tmp_path / name
    path.write_text("\n".join([HEADER, *rows]) + "\n")
    return path


GOOD = "0.5,1,2,3,-33.1,-34.3,-27.7,73.4,-25.9,-65.1,51.5"


def test_parser_reads_good_file(tmp_path):
    path = _write(tmp_path, [GOOD, GOOD.replace("73.4", "80.0")], "good.csv")
    a = human.load_adl_csv(path)
    assert a.dtype == np.float32 and a.shape == (2, 5)
    np.testing.assert_allclose(a[:, 3], [73.4, 80.0], rtol=1e-6)
    np.testing.assert_allclose(a[0], [-33.1, -34.3, -27.7, 73.4, -25.9], rtol=1e-6)


@pytest.mark.parametrize(
    "bad_row, match",
    [
        (GOOD.replace("73.4", "NaN"), r"row 2 \(line 3\), column 8 'elbow flexion-extension': non-finite"),
        (GOOD.replace("-34.3", ""), r"row 2 \(line 3\), column 6 'Shoulder flexion-extension': not a number"),
        (GOOD.replace("-25.9", "abc"), r"row 2 \(line 3\), column 9 'forearm pronation-supination': not a number"),
        (GOOD.replace(",51.5", ""), r"row 2 \(line 3\): 10 columns, the header has 11"),
        (GOOD + ",1.0", r"row 2 \(line 3\): 12 columns, the header has 11"),
    ],
)
def test_parser_errors_name_file_row_column(tmp_path, bad_row, match):
    path = _write(tmp_path, [GOOD, bad_row, GOOD])
    with pytest.raises(ValueError, match=match) as e:
        human.load_adl_csv(path)
    assert str(path) in str(e.value)


def test_parser_header_and_length_errors(tmp_path):
    path = tmp_path / "nohead.csv"
    path.write_text(HEADER.replace("elbow flexion-extension", "elbow") + "\n" + GOOD + "\n" + GOOD + "\n")
    match = r"nohead.csv: header \(line 1\) lacks column\(s\) \['elbow flexion-extension'\]"
    with pytest.raises(ValueError, match=match):
        human.load_adl_csv(path)
    with pytest.raises(ValueError, match="short.csv: 1 data row"):
        human.load_adl_csv(_write(tmp_path, [GOOD], "short.csv"))
    empty = tmp_path / "empty.csv"
    empty.write_text("")
    with pytest.raises(ValueError, match="empty.csv: empty file"):
        human.load_adl_csv(empty)
