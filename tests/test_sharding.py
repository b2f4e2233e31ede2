"""The runs split over several devices give the results of the unsharded program.

Several CPU devices are simulated in a child process (``--xla_force_host_platform_device_count``), as
the flag must be set before JAX starts."""

import json
import os
import subprocess
import sys

import jax
import numpy as np
import pytest

from xsys_jax import sharding

from conftest import ROOT

CHILD = r"""
import json, sys
import jax, numpy as np
from xsys_jax.learn import train
from xsys_jax import logs, sharding
from xsys_jax.config import load_config
from tests.test_cppo import TINY

out = {"devices": len(jax.devices())}
for name, devices in (("one", 1), ("all", 0)):
    cfg = load_config(None, TINY + ["learn.seeds=4", "learn.episodes=2", "learn.eval_episodes=0", f"learn.devices={devices}"])
    res = train.train(cfg, sys.argv[1] + "/" + name, "cppo", progress=False)
    runs = logs.read_runs(sys.argv[1] + "/" + name + "/cppo", "seed*.mcap")
    out[name] = {k: {f: r.table("/train")[f].tolist() for f in ("packet_rate_hz", "mean_error", "cost_cvar", "loss_policy")}
                 for k, r in sorted(runs.items())}
    out[name + "_mesh"] = next(iter(runs.values())).metadata["run"]["devices"]
print("RESULT " + json.dumps(out))
"""


def test_run_mesh_divides_the_runs():
    n = len(jax.devices())
    assert sharding.run_mesh(6).devices.size in [k for k in range(1, n + 1) if 6 % k == 0]
    assert sharding.run_mesh(7, devices=1).devices.size == 1
    with pytest.raises(ValueError, match="n_runs"):
        sharding.run_mesh(0)


@pytest.mark.slow  # about a minute on two cores: a child process compiles the sharded and unsharded rounds
def test_sharded_training_equals_unsharded_on_four_cpu_devices(tmp_path):
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=4", JAX_PLATFORMS="cpu",
               PYTHONPATH=f"{ROOT}{os.pathsep}{ROOT / 'tests'}")
    proc = subprocess.run([sys.executable, "-c", CHILD, str(tmp_path)], cwd=ROOT, env=env, capture_output=True,
                          text=True, timeout=1500)
    assert proc.returncode == 0, proc.stderr[-3000:]
    res = json.loads(next(l for l in proc.stdout.splitlines() if l.startswith("RESULT "))[7:])
    assert res["devices"] == 4
    assert res["one_mesh"] == "1 x cpu" and res["all_mesh"] == "4 x cpu"
    for seed, curves in res["one"].items():
        # the same packets sent; the losses agree to float32 rounding (reductions are ordered differently
        # when each device compiles the program for its share of the runs)
        np.testing.assert_array_equal(res["all"][seed]["packet_rate_hz"], curves["packet_rate_hz"])
        for field, values in curves.items():
            np.testing.assert_allclose(res["all"][seed][field], values, rtol=1e-4, atol=1e-6,
                                       err_msg=f"{seed} {field}")
