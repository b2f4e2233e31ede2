"""MCAP run logs (docs/design.md section 8): JSON messages with JSON schemas, readable by the ``mcap`` CLI and
Foxglove, written incrementally so that a run killed midway leaves a readable file.

Writing::

    with RunWriter("results/x/run.mcap", config=to_dict(cfg)) as log:   # the config goes to /config
        log.write("/train", {"episode": 8, "packet_rate_hz": 12.5, ...})
        log.flush()                                                      # after each chunk of work

Messages are written unchunked and the file is flushed on ``flush()``: every message before the last
flush survives a kill. Each topic's schema is inferred from its first message (numbers, integers,
booleans, strings, arrays of numbers); poses use Foxglove's well-known ``foxglove.PoseInFrame`` schema
(:func:`pose_message`).

Reading::

    run = read_run("results/x/run.mcap")    # also a truncated file
    run.config                              # dict
    run.table("/train")["packet_rate_hz"]   # np.ndarray, one entry per message
    runs = read_runs("results/x")           # every *.mcap below a folder, by path
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Mapping

import numpy as np

from xsys_jax.errors import UserError

__all__ = ["RunWriter", "Run", "RunLogError", "read_run", "read_runs", "pose_message", "write_table", "POSE_IN_FRAME_SCHEMA"]

POSE_IN_FRAME_SCHEMA = {
    "title": "foxglove.PoseInFrame",
    "description": "A timestamped pose for an object or reference frame in 3D space",
    "type": "object",
    "properties": {
        "timestamp": {
            "type": "object",
            "title": "time",
            "properties": {"sec": {"type": "integer", "minimum": 0}, "nsec": {"type": "integer", "minimum": 0}},
        },
        "frame_id": {"type": "string"},
        "pose": {
            "type": "object",
            "properties": {
                "position": {"type": "object", "properties": {k: {"type": "number"} for k in "xyz"}},
                "orientation": {"type": "object", "properties": {k: {"type": "number"} for k in "xyzw"}},
            },
        },
    },
}


def pose_message(t_s: float, pos, quat_wxyz, frame_id: str = "world") -> dict:
    """A ``foxglove.PoseInFrame`` message; the quaternion is given w, x, y, z (MuJoCo's order)."""
    sec = int(math.floor(t_s))
    w, x, y, z = (float(v) for v in quat_wxyz)
    return {
        "timestamp": {"sec": sec, "nsec": int(round((t_s - sec) * 1e9))},
        "frame_id": frame_id,
        "pose": {
            "position": {"x": float(pos[0]), "y": float(pos[1]), "z": float(pos[2])},
            "orientation": {"x": x, "y": y, "z": z, "w": w},
        },
    }


def _json_value(v: Any) -> Any:
    if isinstance(v, (np.generic,)):
        return v.item()
    if isinstance(v, np.ndarray):
        return v.tolist()
    if hasattr(v, "__array__") and not isinstance(v, (str, bytes)):
        return np.asarray(v).tolist()
    if isinstance(v, Mapping):
        return {str(k): _json_value(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_json_value(x) for x in v]
    if isinstance(v, float) and not math.isfinite(v):
        return None if math.isnan(v) else (1e308 if v > 0 else -1e308)
    return v


def _schema_of(value: Any) -> dict:
    if isinstance(value, bool):
        return {"type": "boolean"}
    if isinstance(value, int):
        return {"type": "integer"}
    if isinstance(value, float) or value is None:
        return {"type": "number"}
    if isinstance(value, str):
        return {"type": "string"}
    if isinstance(value, list):
        return {"type": "array", "items": _schema_of(value[0]) if value else {}}
    if isinstance(value, dict):
        return {"type": "object", "properties": {k: _schema_of(v) for k, v in value.items()}}
    raise TypeError(f"cannot log a value of type {type(value).__name__}")


class RunWriter:
    """One run's MCAP log. Topics are created on first write; ``config`` goes to ``/config`` at once."""

    def __init__(self, path: str | Path, config: Mapping[str, Any] | None = None,
                 metadata: Mapping[str, str] | None = None):
        from mcap.writer import CompressionType, Writer

        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file = open(self.path, "wb")
        self._writer = Writer(self._file, use_chunking=False, compression=CompressionType.NONE)
        self._writer.start(profile="", library="xsys_jax")
        self._channels: dict[str, int] = {}
        self._sequence: dict[str, int] = {}
        if metadata:
            self._writer.add_metadata("run", {str(k): str(v) for k, v in metadata.items()})
        if config is not None:
            self.write("/config", dict(config))
        self.flush()

    def _channel(self, topic: str, message: dict, schema: dict | None) -> int:
        if topic not in self._channels:
            if schema is None:
                schema = {"type": "object", "title": topic.strip("/").replace("/", "."), **_schema_of(message)}
            name = schema.get("title", topic.strip("/").replace("/", "."))
            sid = self._writer.register_schema(name=name, encoding="jsonschema", data=json.dumps(schema).encode())
            self._channels[topic] = self._writer.register_channel(topic=topic, message_encoding="json", schema_id=sid)
            self._sequence[topic] = 0
        return self._channels[topic]

    def write(self, topic: str, message: Mapping[str, Any], log_time_ns: int | None = None,
              schema: dict | None = None) -> None:
        msg = _json_value(message)
        channel = self._channel(topic, msg, schema)
        now = time.time_ns() if log_time_ns is None else int(log_time_ns)
        self._writer.add_message(channel_id=channel, log_time=now, publish_time=now,
                                 data=json.dumps(msg, separators=(",", ":")).encode(),
                                 sequence=self._sequence[topic])
        self._sequence[topic] += 1

    def write_pose(self, topic: str, t_s: float, pos, quat_wxyz, frame_id: str = "world") -> None:
        self.write(topic, pose_message(t_s, pos, quat_wxyz, frame_id), log_time_ns=int(round(t_s * 1e9)),
                   schema=POSE_IN_FRAME_SCHEMA)

    def flush(self) -> None:
        self._writer.flush()

    def close(self) -> None:
        if not self._file.closed:
            self._writer.finish()
            self._file.close()

    def __enter__(self) -> "RunWriter":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


@dataclass
class Run:
    """A run read back. Attributes: path; config (the /config message); messages: topic -> list of
    dicts in log order; complete: False when the file was cut short (a killed run); metadata: the file's
    metadata records, name -> {key: value} (e.g. "run": the command, the device); last_message: for a file
    cut short, where it could be read to (the last whole message's topic, number and log time)."""

    path: Path
    config: dict
    messages: dict[str, list[dict]] = field(default_factory=dict)
    complete: bool = True
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    last_message: str = ""

    def table(self, topic: str) -> dict[str, np.ndarray]:
        """Numeric columns of a topic: field -> array over its messages (nested dicts flattened with '.')."""
        rows = [_flatten(m) for m in self.messages.get(topic, [])]
        keys = list(dict.fromkeys(k for r in rows for k in r))
        out = {}
        for k in keys:
            vals = [r.get(k) for r in rows]
            try:
                out[k] = np.asarray(vals)
            except ValueError:
                out[k] = np.asarray(vals, dtype=object)
        return out

    @property
    def topics(self) -> list[str]:
        return list(self.messages)


def _flatten(d: Mapping, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, Mapping):
            out.update(_flatten(v, key + "."))
        else:
            out[key] = v
    return out


class RunLogError(UserError):
    """A file that is not a run log (not an MCAP file, or one whose messages are not a run's JSON)."""


def read_run(path: str | Path) -> Run:
    """Read a run's MCAP file record by record; a file cut short by a kill (no footer, maybe a partial
    last record) yields every message written before the cut, with ``complete = False`` and
    ``last_message`` saying where the cut is. Raises :class:`RunLogError` for a file that is not a run
    log (not MCAP, empty, or with messages not in JSON, e.g. a ROS 2 trajectory)."""
    from mcap.records import Channel, Footer, Header, Message, Metadata
    from mcap.stream_reader import StreamReader

    path = Path(path)
    with open(path, "rb") as f:
        if f.read(8) != b"\x89MCAP0\r\n":
            raise RunLogError(f"{path}: not a run log (not an MCAP file)")
    messages: dict[str, list[dict]] = {}
    channels: dict[int, Channel] = {}
    metadata: dict[str, dict[str, str]] = {}
    complete, library, last = False, None, ""
    with open(path, "rb") as f:
        try:
            for record in StreamReader(f, skip_magic=False).records:
                if isinstance(record, Header):
                    library = record.library
                    if library != "xsys_jax":
                        raise RunLogError(f"{path}: not a run log (written by {library or 'an unnamed library'!r}, "
                                          "not by xsys_jax's run logger)")
                elif isinstance(record, Channel):
                    if record.message_encoding != "json":
                        raise RunLogError(f"{path}: not a run log (topic {record.topic} is {record.message_encoding!r}, "
                                          "not JSON; a trajectory file is read with trajectory.source=file)")
                    channels[record.id] = record
                elif isinstance(record, Message):
                    topic = channels[record.channel_id].topic
                    messages.setdefault(topic, []).append(json.loads(record.data))
                    last = f"{topic} message {len(messages[topic])}"
                elif isinstance(record, Metadata):
                    metadata[record.name] = dict(record.metadata)
                elif isinstance(record, Footer):
                    complete = True
        except RunLogError:
            raise
        except Exception:  # noqa: BLE001 - the truncated end of a killed run
            complete = False
    if library is None:
        raise RunLogError(f"{path}: not a run log (no MCAP header could be read)")
    config = messages.pop("/config")[0] if "/config" in messages else {}
    return Run(path, config, messages, complete, metadata, "" if complete else (last or "no message"))


def read_runs(folder: str | Path, pattern: str = "**/*.mcap") -> dict[str, Run]:
    """Every run log below a folder, keyed by path relative to it (other MCAP files, such as
    trajectories, are left out)."""
    folder = Path(folder)
    runs = {}
    for p in sorted(folder.glob(pattern)):
        try:
            runs[str(p.relative_to(folder))] = read_run(p)
        except RunLogError:
            continue
    return runs


def write_table(path: str | Path, header: Iterable[str], rows: Iterable[Iterable[Any]]) -> None:
    """A markdown table, written atomically."""
    path = Path(path)
    header = list(header)
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for row in rows:
        lines.append("| " + " | ".join(str(c) for c in row) + " |")
    from xsys_jax.fileio import write_text_atomic

    write_text_atomic(path, "\n".join(lines) + "\n")
