"""Pack the human arm recordings into ``xsys_jax/data/human_arm_adl.npz`` (with LICENSE and SOURCE.md).

Reads every ``ADLxxx/ADLxxx<task><side><rep>angles.csv`` of the source folder with
:func:`xsys_jax.trajectories.human.load_adl_csv` (which rejects malformed files, naming file, row and
column), keeps the five retargeting columns as float32 degrees at 100 Hz, and writes one compressed npz:

  angles_deg    [N, 5] float32  all trials concatenated (deg, 100 Hz; columns in ``columns`` order)
  trial_offsets [K + 1] int64   trial k is rows ``trial_offsets[k]:trial_offsets[k + 1]``
  participant   [K] str         e.g. "ADL003"
  trial_name    [K] str         e.g. "ADL003DR4" (task A/C/D/F, side L/R, repetition)
  columns       [5] str         the source header names of the kept columns
  rate_hz       []  float64     100.0

Usage (from the repository root)::

    .venv/bin/python experiments/pack_human_data.py [SOURCE_DIR] [--out xsys_jax/data/human_arm_adl.npz]

SOURCE_DIR defaults to ``../shared/data/human_arm_adl``, relative to the repository root.
"""

from __future__ import annotations

import hashlib
import re
import shutil
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from xsys_jax.errors import ArgumentParser  # noqa: E402
from xsys_jax.trajectories.human import ADL_COLUMNS, ADL_RATE_HZ, load_adl_csv  # noqa: E402

DEFAULT_SOURCE = "../shared/data/human_arm_adl"
DEFAULT_OUT = "xsys_jax/data/human_arm_adl.npz"
TRIAL_RE = re.compile(r"^(ADL\d{3})([A-Z])([LR])(\d+)angles\.csv$")
TASKS = {"A": "reach across", "C": "comb hair", "D": "drink", "F": "reach forward"}


def find_trials(source: Path) -> list[tuple[str, str, Path]]:
    """``(participant, trial_name, path)`` of every angle file under ``source``, sorted by participant,
    task, side and repetition. Raises ``ValueError`` for a CSV whose name does not follow the scheme."""
    found = []
    for path in sorted(source.glob("ADL*/*.csv")):
        m = TRIAL_RE.match(path.name)
        if m is None or m.group(1) != path.parent.name:
            raise ValueError(f"{path}: not an angle file of the form {path.parent.name}<task><L|R><rep>angles.csv")
        pid, task, side, rep = m.groups()
        found.append(((pid, task, side, int(rep)), pid, f"{pid}{task}{side}{rep}", path))
    if not found:
        raise ValueError(f"{source}: no ADLxxx/*angles.csv files")
    return [(pid, name, path) for _, pid, name, path in sorted(found)]


def pack(source: Path) -> dict[str, np.ndarray]:
    """The npz's arrays from the CSVs under ``source``."""
    trials = find_trials(source)
    angles = [load_adl_csv(path) for _, _, path in trials]
    lengths = np.array([len(a) for a in angles], dtype=np.int64)
    return dict(
        angles_deg=np.concatenate(angles).astype(np.float32),
        trial_offsets=np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64),
        participant=np.array([p for p, _, _ in trials]),
        trial_name=np.array([n for _, n, _ in trials]),
        columns=np.array(ADL_COLUMNS),
        rate_hz=np.float64(ADL_RATE_HZ),
    )


def source_md(arrays: dict[str, np.ndarray], npz_bytes: int, command: str) -> str:
    """Text of ``xsys_jax/data/SOURCE.md``: provenance, the subset, the conversion, the command."""
    part = arrays["participant"]
    ids = sorted(set(part.tolist()))
    counts = {p: int((part == p).sum()) for p in ids}
    extra = ", ".join(f"{p} has {c}" for p, c in counts.items() if c != 40)
    names = [str(n) for n in arrays["trial_name"]]
    extras = [n for n in names if int(n[8:]) > 5]
    n = len(arrays["angles_deg"])
    digest = hashlib.sha256(np.ascontiguousarray(arrays["angles_deg"]).tobytes()).hexdigest()
    cols = "\n".join(f"  {i}. {c}" for i, c in enumerate(arrays["columns"].tolist()))
    return f"""# human_arm_adl.npz: real human arm motion (activities of daily living)

Origin: the public GitHub repository `MiaH-kin/UE_ADLdatabase` by MiaH-kin (San Francisco State
University), MIT License (copied here as `LICENSE`). Upper-limb kinematics of young healthy adults doing
activities of daily living, Vicon motion capture at 100 Hz; the processed angle files were cut at 3 %
finger velocity (onset/offset) and low-pass filtered (4th-order Butterworth, 10 Hz) by the authors.

Subset taken: the processed joint-angle files only (`ADLxxx/ADLxxx<task><side><rep>angles.csv`; the raw
marker files are not used), all {len(ids)} participants ({ids[0]}..{ids[-1]}) and all {len(names)} trials:
40 per participant ({extra}: extra drinking repetitions {', '.join(extras)}).
Tasks: A reach across, C comb hair, D drink, F reach forward; side L or R; repetition 1..5.
Of the eleven columns only the five used to retarget onto Panda joints 1..5 are kept, in this order:

{cols}

(dropped: Finger Velocity, Scap_X, Scap_Y, Scap_Z, wrist flexion-extension, wrist radial-ulnar deviation).

Conversion: each CSV is parsed by `xsys_jax.trajectories.human.load_adl_csv` (every cell must be a finite
number, every row as long as the header), the five columns are kept as float32 degrees at 100 Hz (row k
of a trial is at k / 100 s), unchanged otherwise, and all trials are concatenated in the order
participant, task, side, repetition. Keys of the compressed npz:

- `angles_deg` [{n}, 5] float32, degrees, 100 Hz ({n} samples, {n / ADL_RATE_HZ / 60:.1f} min);
  sha256 of its little-endian bytes: `{digest}`
- `trial_offsets` [{len(names) + 1}] int64: trial k is rows `trial_offsets[k]:trial_offsets[k + 1]`
- `participant` [{len(names)}] str, `trial_name` [{len(names)}] str (e.g. `ADL003DR4`)
- `columns` [5] str, `rate_hz` = 100.0

File size: {npz_bytes} bytes ({npz_bytes / 2**20:.2f} MiB).

Retargeting onto the Panda and upsampling to 1 kHz happen at load time, in
`xsys_jax/trajectories/human.py` (its docstring gives the map's constants).

Made by (from the repository root):

    {command}
"""


def main(argv: list[str] | None = None) -> int:
    """The command; a user error is one line on stderr and exit code 2 (:func:`xsys_jax.errors.run`)."""
    from xsys_jax import errors

    return errors.run(_main, argv)


def _main(argv=None) -> int:
    ap = ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("source", nargs="?", default=DEFAULT_SOURCE, help="dataset folder, relative to the repository root")
    ap.add_argument("--out", default=DEFAULT_OUT, help="npz to write, relative to the repository root")
    args = ap.parse_args(argv)
    source = (REPO / args.source).resolve()
    out = REPO / args.out
    arrays = pack(source)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(out.name + ".tmp.npz")
    np.savez_compressed(tmp, **arrays)
    tmp.replace(out)
    shutil.copyfile(source / "LICENSE", out.parent / "LICENSE")
    command = " ".join([".venv/bin/python", "experiments/pack_human_data.py", args.source])
    if args.out != DEFAULT_OUT:
        command += f" --out {args.out}"
    size = out.stat().st_size
    (out.parent / "SOURCE.md").write_text(source_md(arrays, size, command))
    n_trials = len(arrays["trial_name"])
    n_rows = len(arrays["angles_deg"])
    print(f"wrote {out.relative_to(REPO)}: {n_trials} trials, {n_rows} samples, {size} bytes ({size / 2**20:.2f} MiB)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
