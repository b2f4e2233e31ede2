"""Run from the repository root: python results/ablation-paper/refront.py FOLDER FRONT

Redraws FOLDER's scheduler.md, scheduler.png and summary.json (a run of experiments/scheduler.py) against
another front.mcap made on the same evaluation episodes (front_points.py's), from the outputs' results
saved in FOLDER/summary.json; copies FRONT to FOLDER/front.mcap."""
import json
import shutil
import sys
from pathlib import Path

sys.path.insert(0, "experiments")
import scheduler as S
from xsys_jax.fileio import write_text_atomic

folder, front_path = Path(sys.argv[1]), Path(sys.argv[2])
summary = json.loads((folder / "summary.json").read_text())
rows = []
for s in summary["seeds"]:
    row = dict(threshold_offset=s["threshold_offset"], calibration=s["calibration"])
    for mode, pre in S.MODES:
        if mode in s:
            d = s[mode]
            row.update({pre + "packet_rate_hz": d["packet_rate_hz"], pre + "mean_error": d["mean_error"],
                        pre + "constraint_statistic": d["cvar_qc"], pre + "constraint_ok": d["held"],
                        pre + "joint_rate_hz": d["joint_rate_hz"]})
    rows.append(row)
if front_path.resolve() != (folder / "front.mcap").resolve():
    shutil.copyfile(front_path, folder / "front.mcap")
points = S.read_front(folder / "front.mcap")
summary["seeds"] = S.compare(rows, points)
write_text_atomic(folder / "summary.json", json.dumps(summary, indent=2) + "\n")
note = (folder / "scheduler.md").read_text().splitlines()[0]
note += (f" The pose trigger's front has thresholds 0.034 and 0.048 added on the same episodes "
         f"(`python results/ablation-paper/front_points.py`), and the table was redrawn "
         f"(`python results/ablation-paper/refront.py {folder} {front_path}`).")
statistic = "CVaR of Q_c" if summary["statistic"] == "cvar" else "mean of Q_c"
S.report(summary["seeds"], points, summary["budget"], folder, note, statistic)
S.figure(summary["seeds"], points, summary["budget"], folder / "scheduler.png", statistic)
print(f"wrote {folder / 'scheduler.md'}")
