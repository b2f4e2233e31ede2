"""MCAP run logs: round trip, schemas, a killed writer's file, Foxglove poses."""

import json
import subprocess
import sys

import numpy as np

from xsys_jax import logs


def test_round_trip_and_tables(tmp_path):
    path = tmp_path / "run.mcap"
    with logs.RunWriter(path, config={"system": {"num_joints": 5}, "seed": 3}) as log:
        for k in range(5):
            log.write("/train", {"episode": k, "packet_rate_hz": 10.0 - k, "constraint_ok": k % 2 == 0,
                                 "per_joint": np.arange(3) * k})
        log.write_pose("/eval/real_pose", 1.25, [0.1, 0.2, 0.3], [1.0, 0.0, 0.0, 0.0])
    run = logs.read_run(path)
    assert run.complete and run.config == {"system": {"num_joints": 5}, "seed": 3}
    table = run.table("/train")
    np.testing.assert_array_equal(table["episode"], np.arange(5))
    np.testing.assert_allclose(table["packet_rate_hz"], 10.0 - np.arange(5))
    np.testing.assert_array_equal(table["constraint_ok"], [True, False, True, False, True])
    np.testing.assert_array_equal(table["per_joint"][4], [0, 4, 8])
    pose = run.table("/eval/real_pose")
    assert pose["pose.position.y"][0] == 0.2 and pose["pose.orientation.w"][0] == 1.0
    assert pose["timestamp.sec"][0] == 1 and pose["timestamp.nsec"][0] == 250_000_000


def test_schemas_are_json_schema(tmp_path):
    from mcap.reader import make_reader

    path = tmp_path / "run.mcap"
    with logs.RunWriter(path) as log:
        log.write("/train", {"episode": 1, "cvar": 0.5, "ok": True})
        log.write_pose("/pose", 0.0, [0, 0, 0], [1, 0, 0, 0])
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        schemas = {s.name: json.loads(s.data) for s in summary.schemas.values()}
        assert all(s.encoding == "jsonschema" for s in summary.schemas.values())
        assert all(c.message_encoding == "json" for c in summary.channels.values())
    assert schemas["train"]["properties"] == {"episode": {"type": "integer"}, "cvar": {"type": "number"},
                                              "ok": {"type": "boolean"}}
    assert "foxglove.PoseInFrame" in schemas


def test_killed_run_leaves_a_readable_file(tmp_path):
    path = tmp_path / "killed.mcap"
    code = f"""
import os
from xsys_jax import logs
log = logs.RunWriter({str(path)!r}, config={{"seed": 1}})
for k in range(7):
    log.write("/train", {{"episode": k}})
    log.flush()
os._exit(9)  # killed: no footer, no summary
"""
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, timeout=60)
    assert proc.returncode == 9
    run = logs.read_run(path)
    assert not run.complete and run.config == {"seed": 1}
    np.testing.assert_array_equal(run.table("/train")["episode"], np.arange(7))


def test_read_runs_of_a_folder_and_markdown_table(tmp_path):
    for name in ("a", "b"):
        with logs.RunWriter(tmp_path / "runs" / f"{name}.mcap", config={"name": name}) as log:
            log.write("/eval", {"x": 1.0})
    runs = logs.read_runs(tmp_path / "runs")
    assert sorted(runs) == ["a.mcap", "b.mcap"] and runs["b.mcap"].config["name"] == "b"
    logs.write_table(tmp_path / "t.md", ["a", "b"], [[1, 2], [3, 4]])
    assert (tmp_path / "t.md").read_text() == "| a | b |\n|---|---|\n| 1 | 2 |\n| 3 | 4 |\n"


def test_metadata_records_are_read_back(tmp_path):
    from xsys_jax import logs as L

    with L.RunWriter(tmp_path / "m.mcap", config={"a": 1}, metadata={"device": "X", "seed": 3}) as w:
        w.write("/train", {"episode": 1})
    run = L.read_run(tmp_path / "m.mcap")
    assert run.metadata == {"run": {"device": "X", "seed": "3"}} and run.config == {"a": 1}
