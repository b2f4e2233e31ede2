"""Compare the attention rows of predictor_eval.md tables: each candidate's MSE over the first
table's, per held-out set, schedule and horizon (10 .. 500 ms), its geometric mean, and the candidate
over the best classical forecaster of its own table.

    python results/predictor/compact/compare.py REF/predictor_eval.md OUT1/predictor_eval.md ...
"""

import re
import sys

import numpy as np


def tables(path):
    out, key = {}, None
    for line in open(path):
        m = re.match(r"\*\*(.+?)\*\*, schedule (\S+)", line)
        if m:
            key = (m.group(1).split(" (")[0], m.group(2))
        elif line.startswith("| ") and key and not line.startswith("| forecaster"):
            cells = [c.strip().strip("*") for c in line.strip().strip("|").split("|")]
            out.setdefault(key, {})[cells[0]] = np.array([float(c.split(" / ")[0]) for c in cells[1:]])
    return out


def main(ref, *others):
    base = tables(ref)
    for path in others:
        cand = tables(path)
        ratios = []
        print(f"## {path}: attention MSE / {ref}'s (10 .. 500 ms)")
        for key, rows in base.items():
            r = cand[key]["attention"] / rows["attention"]
            best = np.minimum.reduce([v for k, v in rows.items() if k != "attention"])
            ratios.append(r)
            print(f"{key[0]:9s} {key[1]:22s} " + " ".join(f"{v:5.2f}" for v in r)
                  + "   vs best classical " + " ".join(f"{v:5.2f}" for v in cand[key]["attention"] / best))
        print(f"geometric mean {np.exp(np.mean(np.log(ratios))):.3f}; from 100 ms "
              f"{np.exp(np.mean(np.log(np.array(ratios)[:, 3:]))):.3f}\n")


if __name__ == "__main__":
    main(*sys.argv[1:])
