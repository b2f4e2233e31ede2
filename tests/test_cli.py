"""The command line: generate round trips through the loaders; user mistakes give one clear line, no traceback."""

import os
import subprocess
import sys

import numpy as np

from xsys_jax.__main__ import main
from xsys_jax.trajectories import files, synthetic
from xsys_jax.config import SyntheticConfig

import jax


def test_generate_writes_what_the_generator_makes(tmp_path, capsys):
    out = tmp_path / "traj.csv"
    assert main(["generate", "--out", str(out), "system.episode_ms=3000", "system.w_l_ms=1000",
                 "system.w_p_ms=1000", "seed=4"]) == 0
    loaded = files.load_csv(out)
    direct = synthetic.generate_batch(jax.random.key(4), 1, 3000, SyntheticConfig(), 5).q[0]
    assert loaded.q.shape == (3000, 7)
    np.testing.assert_allclose(loaded.q, direct, atol=1e-6)  # %.9g text keeps float32 exactly enough
    mcap = tmp_path / "traj.mcap"
    assert main(["generate", "--out", str(mcap), "--episodes", "2", "system.episode_ms=3000",
                 "system.w_l_ms=1000", "system.w_p_ms=1000", "seed=4"]) == 0
    second = files.load_mcap(mcap, topic="/episode_1/joint_states")
    batch = synthetic.generate_batch(jax.random.key(4), 2, 3000, SyntheticConfig(), 5).q
    np.testing.assert_allclose(second.q, batch[1], atol=1e-6)


def test_bad_config_is_one_line_without_traceback(tmp_path):
    for args in (["system.n_c_ms=0"], ["system.h_ms=3000"], ["system.nope=1"]):
        proc = subprocess.run([sys.executable, "-m", "xsys_jax", "generate", "--out", str(tmp_path / "x.csv"), *args],
                              capture_output=True, text=True, timeout=120)
        assert proc.returncode == 2
        assert "Traceback" not in proc.stderr
        assert proc.stderr.startswith("error: ") and args[0].split("=")[0] in proc.stderr
    assert not (tmp_path / "x.csv").exists()


def test_bad_trajectory_file_is_reported_by_name(tmp_path, capsys):
    bad = tmp_path / "rec.csv"
    bad.write_text("time,joint1\n0.0,0.1\n0.001,nan\n")
    rc = main(["generate", "--out", str(tmp_path / "y.mcap"), "trajectory.source=file", f"trajectory.path={bad}"])
    err = capsys.readouterr().err
    assert rc == 2 and "rec.csv" in err and "line 3" in err and "joint1" in err
    assert not (tmp_path / "y.mcap").exists()


def test_train_and_evaluate_refuse_user_mistakes_in_one_line(tmp_path, capsys):
    assert main(["train", "--variant", "nope", "--out", str(tmp_path)]) == 2
    got = capsys.readouterr()
    assert "unknown variant 'nope'" in got.err and got.out == ""  # refused before the run's header
    blocked = tmp_path.parent / f"{tmp_path.name}_file"
    blocked.write_text("")
    assert main(["train", "--out", str(blocked / "runs")]) == 2  # a folder that cannot be made
    got = capsys.readouterr()
    assert blocked.name in got.err and len(got.err.strip().splitlines()) == 1 and got.out == ""
    assert main(["train", "learn.segment_ms=700", "--out", str(tmp_path)]) == 2
    assert "learn.segment_ms=700" in capsys.readouterr().err
    assert main(["evaluate", "--policy", str(tmp_path / "missing.npz"), "--out", str(tmp_path)]) == 2
    assert "missing.npz does not exist" in capsys.readouterr().err
    assert main(["train", "--seeds", "0", "--out", str(tmp_path / "t")]) == 2
    assert "--seeds 0: must be at least 1" in capsys.readouterr().err
    junk = tmp_path.parent / f"{tmp_path.name}_junk.npz"
    junk.write_bytes(b"not a policy")
    assert main(["evaluate", "--policy", str(junk), "--out", str(tmp_path / "e")]) == 2
    err = capsys.readouterr().err
    assert "junk.npz" in err and "Traceback" not in err
    assert not any(tmp_path.iterdir())  # nothing half-written


PRECISION_CHILD = """
import importlib.util, sys
spec = importlib.util.spec_from_file_location("entry", sys.argv[1])
spec.loader.exec_module(importlib.util.module_from_spec(spec))  # runs the module's top level, not its main
import jax
print(jax.config.jax_default_matmul_precision)
"""
ENTRIES = ["xsys_jax/__main__.py", *(f"experiments/{n}.py" for n in (
    "ablation", "baselines", "bench", "paper_figures", "probe", "profile_round", "scaling", "scheduler", "sweep"))]


def test_every_command_runs_float32_products_unless_the_environment_says_otherwise():
    """Each entry point that traces the system pins JAX's matmul precision to "highest" (TF32 products on
    a GPU otherwise) before anything imports JAX, and leaves a value set in the environment alone: run for
    the package's command, read from the source for the scripts."""
    import ast
    from conftest import ROOT
    base = {k: v for k, v in os.environ.items() if k != "JAX_DEFAULT_MATMUL_PRECISION"}
    for env, want in ((base, "highest"), ({**base, "JAX_DEFAULT_MATMUL_PRECISION": "tensorfloat32"}, "tensorfloat32")):
        out = subprocess.run([sys.executable, "-c", PRECISION_CHILD, str(ROOT / ENTRIES[0])],
                             env={**env, "PYTHONPATH": str(ROOT)}, capture_output=True, text=True, timeout=120, cwd=ROOT)
        assert out.returncode == 0, out.stderr[-500:]
        assert out.stdout.split()[-1] == want
    for entry in ENTRIES:
        body = ast.parse((ROOT / entry).read_text()).body
        pin = [n.lineno for n in body if isinstance(n, ast.Expr) and "JAX_DEFAULT_MATMUL_PRECISION" in ast.unparse(n)
               and ast.unparse(n).startswith("os.environ.setdefault(")]
        jax_imports = [n.lineno for n in body if isinstance(n, (ast.Import, ast.ImportFrom)) and any(
            (a.name if isinstance(n, ast.Import) else (n.module or "")).split(".")[0] in ("jax", "xsys_jax")
            for a in n.names)]
        assert pin and ast.literal_eval(ast.unparse(body[[n.lineno for n in body].index(pin[0])].value.args[1])) == "highest", entry
        assert not jax_imports or pin[0] < min(jax_imports), entry
