"""Every user mistake is one line on stderr naming what and where, exit code 2, and no output: a corpus
of bad command lines and bad files, run through the CLI and the experiment scripts in process."""

import time

import jax
import numpy as np
import pytest

from xsys_jax import logs
from xsys_jax.__main__ import main
from xsys_jax.config import Config
from xsys_jax.learn import policy as pol
from xsys_jax.trajectories import files

from conftest import load_experiment

SHORT = "system.episode_ms=3000"


@pytest.fixture(scope="module")
def bad(tmp_path_factory):
    """The bad files, and one good policy and trajectory to misuse."""
    d = tmp_path_factory.mktemp("bad")
    rng = np.random.default_rng(0)
    (d / "random.bin").write_bytes(rng.bytes(2000))
    (d / "random.npz").write_bytes(rng.bytes(2000))
    (d / "empty.npz").write_bytes(b"")
    (d / "magic.mcap").write_bytes(b"\x89MCAP0\r\n" + rng.bytes(500))
    np.save(d / "single.npy", np.zeros(3))
    (d / "bad.toml").write_text("[system\nnum_joints = 5\n")
    (d / "typo.toml").write_text("[learn]\nseedz = 3\n")
    (d / "notime.csv").write_text("when,joint1\n0,0.1\n0.001,0.1\n")
    (d / "text.csv").write_text("time,joint1\n0,0.1\n0.001,abc\n")
    (d / "nan.csv").write_text("time,joint1\n0,0.1\n0.001,nan\n")
    (d / "backwards.csv").write_text("time,joint1\n0,0.1\n0.002,0.1\n0.001,0.1\n")
    (d / "deg.csv").write_text("time,joint1\n0,45\n0.001,46\n")
    (d / "traj.txt").write_text("0 0.1\n")
    cfg = Config().replace(system=dict(episode_ms=3000.0))
    files.write_joint_states_mcap(d / "two.mcap", {f"/arm{k}/joint_states": (np.arange(3000) / 1e3, np.zeros((3000, 7)))
                                                   for k in range(2)})
    files.write_joint_states_mcap(d / "episodes.mcap", {f"/episode_{k}/joint_states": (np.arange(3000) / 1e3,
                                                                                       np.zeros((3000, 7)))
                                                        for k in range(2)})
    whole = (d / "episodes.mcap").read_bytes()
    (d / "cut.mcap").write_bytes(whole[: len(whole) // 2])
    template = jax.tree_util.tree_map(lambda s: np.zeros(s.shape, s.dtype), pol._template(cfg))
    pol.save_policy(d / "policy.npz", template, cfg)
    return d


def _traj(path):
    return ["trajectory.source=file", f"trajectory.path={path}"]


# (name, argv with {d} for the folder, a fragment the message must hold)
CLI = [
    ("typo key", ["generate", "system.num_joint=5"], "did you mean system.num_joints?"),
    ("typo section", ["generate", "sytem.num_joints=5"], "did you mean system?"),
    ("typo in a file", ["generate", "--config", "{d}/typo.toml"], "did you mean learn.seeds?"),
    ("no '='", ["generate", "system.num_joints"], "expected key=value"),
    ("not an integer", ["generate", "system.num_joints=five"], "expected an integer"),
    ("out of range", ["generate", "system.num_joints=9"], "the Panda has 7 joints"),
    ("missing config", ["generate", "--config", "{d}/none.toml"], "does not exist"),
    ("bad TOML", ["generate", "--config", "{d}/bad.toml"], "is not valid TOML"),
    ("zero episodes", ["generate", "--episodes", "0"], "--episodes 0: must be at least 1"),
    ("negative episodes", ["generate", "--episodes", "-2"], "--episodes -2: must be at least 1"),
    ("unknown output type", ["generate", "--out", "{d}/out/o.txt"], "unknown file type '.txt'"),
    ("CSV of two episodes", ["generate", "--out", "{d}/out/o.csv", "--episodes", "2"], "CSV and NPY hold one"),
    ("zero seeds", ["train", "--seeds", "0"], "--seeds 0: must be at least 1"),
    ("zero time limit", ["train", "--time-limit", "0"], "--time-limit 0: must be positive"),
    ("evaluate zero episodes", ["evaluate", "--policy", "{d}/policy.npz", "--episodes", "0"], "must be at least 1"),
    ("missing policy", ["evaluate", "--policy", "{d}/none.npz"], "does not exist"),
    ("policy of random bytes", ["evaluate", "--policy", "{d}/random.bin"], "not a zip archive"),
    ("policy that is .npy", ["evaluate", "--policy", "{d}/single.npy"], "it is an .npy file"),
    ("policy that is MCAP", ["evaluate", "--policy", "{d}/magic.mcap"], "an MCAP file"),
    ("empty policy", ["evaluate", "--policy", "{d}/empty.npz"], "(empty)"),
    ("policy with more joints", ["evaluate", "--policy", "{d}/policy.npz", "system.num_joints=7"],
     "trained with system.num_joints = 5 (given 7)"),
    ("policy with another width", ["evaluate", "--policy", "{d}/policy.npz", "learn.hidden=32"],
     "learn.hidden = 64 (given 32)"),
    ("file source without path", ["generate", "trajectory.source=file"], "needs a path"),
    ("trajectory missing", ["generate", *_traj("{d}/none.csv")], "none.csv"),
    ("no time column", ["generate", *_traj("{d}/notime.csv")], "missing time column"),
    ("text in a cell", ["generate", *_traj("{d}/text.csv")], "line 3"),
    ("NaN in a cell", ["generate", *_traj("{d}/nan.csv")], "line 3"),
    ("time going back", ["generate", *_traj("{d}/backwards.csv")], "not strictly increasing"),
    ("degrees as radians", ["generate", *_traj("{d}/deg.csv")], "deg"),
    ("unknown trajectory type", ["generate", *_traj("{d}/traj.txt")], "unknown file type '.txt'"),
    ("npz of random bytes", ["generate", *_traj("{d}/random.npz")], "not a NumPy .npy or .npz file"),
    ("truncated MCAP", ["generate", *_traj("{d}/cut.mcap")], "truncated"),
    ("two topics, none chosen", ["generate", *_traj("{d}/two.mcap")], "choose one with trajectory.topic"),
    ("episode not in the file", ["generate", *_traj("{d}/episodes.mcap"), "trajectory.episode=5"],
     "no topic /episode_5/joint_states"),
    ("topic and episode", ["generate", *_traj("{d}/episodes.mcap"), "trajectory.episode=1",
                           "trajectory.topic=/episode_1/joint_states"], "not both"),
    ("episode below -1", ["generate", "trajectory.episode=-3"], "trajectory.episode"),
    ("topic not in the file", ["generate", *_traj("{d}/two.mcap"), "trajectory.topic=/arm9/joint_states"],
     "no messages on topic '/arm9/joint_states'"),
]


@pytest.mark.parametrize("name,argv,fragment", CLI, ids=[c[0] for c in CLI])
def test_a_cli_mistake_is_one_line_exit_2_and_no_output(bad, capsys, name, argv, fragment):
    out = bad / "out"
    argv = [a.format(d=bad) for a in argv]
    if "--out" not in argv:
        argv += ["--out", str(out / ("o.mcap" if argv[0] == "generate" else "run"))]
    if argv[0] != "evaluate":
        argv.append(SHORT)
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: ") and "Traceback" not in err[0], err
    assert fragment in err[0]
    assert not out.exists(), sorted(p.name for p in out.rglob("*"))


def test_the_experiment_scripts_report_user_errors_as_the_cli_does(bad, capsys, tmp_path):
    bl = load_experiment("baselines")
    assert bl.main([*_traj(bad / "notime.csv"), "--out", str(tmp_path / "bl")]) == 2
    assert capsys.readouterr().err.strip().splitlines()[-1].startswith("error: ")
    assert bl.main(["system.num_joint=5", "--out", str(tmp_path / "bl")]) == 2
    assert "did you mean" in capsys.readouterr().err
    sched = load_experiment("scheduler")
    assert sched.main(["learn.seedz=1", "--out", str(tmp_path / "s")]) == 2
    assert "did you mean learn.seeds?" in capsys.readouterr().err
    assert not (tmp_path / "bl").exists() and not (tmp_path / "s").exists()
    # --families takes family names up to the first key=value: the override after it is read as one
    assert sched.main(["--families", "random", "task_trigger", "learn.seedz=1", "--out", str(tmp_path / "s")]) == 2
    assert "did you mean learn.seeds?" in capsys.readouterr().err
    assert sched.main(["--time-limit", "-1", "--out", str(tmp_path / "s")]) == 2
    assert capsys.readouterr().err.strip() == "error: --time-limit must be 0 or more seconds"
    assert sched.main(["--recalibrate", "--out", str(tmp_path / "s")]) == 2
    assert capsys.readouterr().err.strip() == "error: --recalibrate calibrates saved outputs: needs --policies"
    assert sched.main(["--policies", str(tmp_path / "s"), "--out", str(tmp_path / "s" / ".")]) == 2
    assert "is the --policies folder" in capsys.readouterr().err
    assert not (tmp_path / "s").exists()
    # a usage mistake is one line pointing to the help, not argparse's usage block
    for name, argv, fragment in (("scheduler", ["--families", "nothing"], "invalid choice: 'nothing'"),
                                 ("ablation", ["--bogus"], "unrecognized arguments: --bogus"),
                                 ("sweep", ["--time-limit", "x"], "invalid float value"),
                                 ("bench", ["--only", "nothing"], "invalid choice: 'nothing'")):
        assert load_experiment(name).main(argv) == 2, name
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and fragment in err[0] and err[0].endswith(" --help)"), (name, err)


def test_read_run_refuses_what_is_not_a_run_log_and_says_where_a_cut_log_ends(bad, tmp_path):
    for name, fragment in (("random.bin", "not an MCAP file"), ("empty.npz", "not an MCAP file"),
                           ("episodes.mcap", "not by xsys_jax's run logger"), ("magic.mcap", "no MCAP header")):
        with pytest.raises(logs.RunLogError, match=fragment):
            logs.read_run(bad / name)
    with logs.RunWriter(tmp_path / "run.mcap", config={"a": 1}) as w:
        for i in range(100):
            w.write("/train", dict(i=i))
    whole = (tmp_path / "run.mcap").read_bytes()
    (tmp_path / "cut.mcap").write_bytes(whole[: len(whole) * 2 // 3])
    cut = logs.read_run(tmp_path / "cut.mcap")
    n = len(cut.messages["/train"])
    assert not cut.complete and 10 < n < 100 and cut.last_message == f"/train message {n}"
    assert [m["i"] for m in cut.messages["/train"]] == list(range(n))
    (tmp_path / "traj.mcap").write_bytes((bad / "episodes.mcap").read_bytes())
    assert list(logs.read_runs(tmp_path)) == ["cut.mcap", "run.mcap"]  # the trajectory is not a run


def test_config_prints_every_key_as_toml_that_reads_back(capsys, tmp_path):
    from xsys_jax.config import describe, load_config

    assert main(["config", "learn.seeds=3", "system.delay_std_ms=2"]) == 0
    text = capsys.readouterr().out
    (tmp_path / "c.toml").write_text(text)
    assert load_config(tmp_path / "c.toml") == Config().replace(learn=dict(seeds=3), system=dict(delay_std_ms=2.0))
    rows = describe()
    assert all(meaning for _, _, meaning in rows), [k for k, _, m in rows if not m]
    assert len([ln for ln in text.splitlines() if " = " in ln]) == len(rows)
    assert "num_joints = 5  # I, the scheduled joints" in text


def test_time_columns_by_their_common_names(tmp_path):
    q = "0.1\n0.2\n0.3\n"
    for header, times in (("time_s", ["0", "0.001", "0.002"]), ("timestamp", ["0", "0.001", "0.002"]),
                          ("timestamp", ["1700000000000000000", "1700000000001000000", "1700000000002000000"]),
                          ("timestamp", ["1700000000000", "1700000000001", "1700000000002"]),
                          ("time_ns", ["5000000", "6000000", "7000000"]),
                          ("%time,field.header.stamp", ["9,1700000000000000000", "3,1700000000001000000",
                                                        "1,1700000000002000000"])):
        rows = "\n".join(f"{t},{v}" for t, v in zip(times, q.split()))
        (tmp_path / "t.csv").write_text(f"{header},joint1\n{rows}\n")
        traj = files.load_csv(tmp_path / "t.csv")
        # rtol 1e-4: epoch nanoseconds in float64 are exact to 128 ns, 1e-4 of a 1 ms step
        np.testing.assert_allclose(np.asarray(traj.q[:, 0]), [0.1, 0.2, 0.3], rtol=1e-4, err_msg=header)


def test_a_generated_multi_episode_mcap_is_read_back_as_its_episodes(tmp_path, capsys):
    from xsys_jax.trajectories import sources

    assert main(["generate", "--episodes", "3", "--out", str(tmp_path / "g.mcap"), SHORT]) == 0
    cfg = Config().replace(system=dict(episode_ms=3000.0))
    made = sources.episodes(cfg, jax.random.key(cfg.seed), 3).q
    back = cfg.replace(trajectory=dict(source="file", path=str(tmp_path / "g.mcap")))
    np.testing.assert_allclose(np.asarray(sources.episodes(back, jax.random.key(1), 3).q), np.asarray(made), atol=1e-6)
    one = back.replace(trajectory=dict(episode=2))
    np.testing.assert_allclose(np.asarray(sources.episodes(one, jax.random.key(1), 1).q[0]), np.asarray(made[2]),
                               atol=1e-6)
    capsys.readouterr()
    sources.episodes(one, jax.random.key(1), 2)  # 3 s for two episodes of 3 s: tiled, and said so
    assert "tiled back and forth" in capsys.readouterr().err


def test_progress_says_compiling_and_measures_rate_from_the_first_step(monkeypatch):
    import io

    from xsys_jax import progress

    clock = iter([0.0, 0.0, 100.0, 100.0, 101.0, 101.0, 101.0])
    monkeypatch.setattr(progress.time, "perf_counter", lambda: next(clock))
    stream = io.StringIO()
    bar = progress.Progress(10, "train", unit="ep", stream=stream, log_every=0.0)
    bar.update(1)  # at 100 s: the first step, compilation included
    bar.update(1)  # at 101 s: one episode per second from here
    lines = stream.getvalue().splitlines()
    assert lines[0].startswith("train: compiling and running the first step")
    assert "<--:--, -- ep/s]" in lines[1]  # no rate yet after the first step
    assert "[01:41<00:08, 1 ep/s]" in lines[2]  # 8 episodes left at 1 ep/s (not 101 s / 2 episodes)


def test_progress_in_a_log_says_it_is_still_compiling_until_the_first_step():
    import io

    from xsys_jax import progress

    stream = io.StringIO()
    bar = progress.Progress(4, "train", unit="ep", stream=stream, heartbeat_s=0.05)
    time.sleep(0.3)
    bar.update(1)
    before = stream.getvalue().count("compiling and running the first step")
    time.sleep(0.2)
    text = stream.getvalue()
    assert before >= 3  # the first line and at least two heartbeats
    assert text.count("compiling and running the first step") == before  # none after the first step
    assert all(line.startswith("train") for line in text.splitlines())


def test_the_demo_says_whether_the_constraint_held():
    from xsys_jax.__main__ import constraint_line

    ev = [dict(constraint_ok=True, constraint_statistic=1.114, constraint_budget=2.0),
          dict(constraint_ok=False, constraint_statistic=2.806, constraint_budget=2.0)]
    assert constraint_line(ev).startswith("constraint held in 1/2 seeds (CVaR of Q_c 1.11, 2.81 against the budget 2.00")


def test_runs_of_make_demo_and_the_cli_go_where_git_does_not_look():
    from pathlib import Path

    from xsys_jax.__main__ import _parser

    root = Path(__file__).resolve().parents[1]
    assert "runs/" in (root / ".gitignore").read_text().split()
    make = (root / "Makefile").read_text()
    assert "demo --out $(RUNS)/demo" in make and "SWEEP_OUT ?= $(RUNS)/sweep" in make and "RUNS ?= runs" in make
    for cmd in ("demo", "train", "evaluate"):
        argv = [cmd] + (["--policy", "p.npz"] if cmd == "evaluate" else [])
        assert _parser().parse_args(argv).out.startswith("runs/")


def test_no_warp_notice_on_the_console(tmp_path):
    import subprocess
    import sys

    code = "from xsys_jax.system import kinematics; kinematics.quiet_import_mjx(); import brax.kinematics"
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert "warp" not in (done.stdout + done.stderr).lower()
    loud = subprocess.run([sys.executable, "-c", "import brax.kinematics"], capture_output=True, text=True, check=True)
    try:
        import warp  # noqa: F401
    except ImportError:  # without Warp installed, brax alone prints the notice: the test above can fail
        assert "warp" in (loud.stdout + loud.stderr).lower()


def test_an_output_folder_that_cannot_be_made_is_named_before_anything_is_made(tmp_path, monkeypatch):
    import os

    from xsys_jax import errors

    blocked = tmp_path / "a-file"
    blocked.write_text("")
    with pytest.raises(errors.UsageError, match="a-file is not a folder"):
        errors.writable_folder(blocked / "runs" / "x")
    errors.writable_folder(tmp_path / "new" / "deeper")  # a folder that can be made: nothing raised, nothing made
    monkeypatch.setattr(os, "access", lambda path, mode: False)  # a read-only folder (root writes anywhere)
    with pytest.raises(errors.UsageError, match=f"{tmp_path.name} is not writable"):
        errors.writable_folder(tmp_path / "new")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a-file"]
