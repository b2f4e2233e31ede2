"""Run a command of ``experiments/`` with a window predictor's predictions deferred to one batch per chunk of
slots (``pipeline.scan_deferred``, ``on``) or slot by slot (``off``): ``pipeline.DEFER_PREDICTIONS`` is
set first (it is read when the programs are traced), then the script runs as ``__main__``. Needs
``deferred.patch`` applied.

    python results/bench/deferred-means/defer.py on|off experiments/SCRIPT.py ARGS...

e.g. ``defer.py off experiments/profile_round.py --out OUT --no-trace --programs rollout
learn.predictor=attention system.predict_every=10``. Where the script wrote ``OUT/timing.json``
(profile_round) or ``OUT/training-*.json`` (bench), ``deferred`` is added to it.
"""

import json
import runpy
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[3]
sys.path.insert(0, str(ROOT))


def main(argv) -> int:
    if len(argv) < 2 or argv[0] not in ("on", "off"):
        print("error: usage: defer.py on|off experiments/SCRIPT.py ARGS...", file=sys.stderr)
        return 2
    from xsys_jax.system import pipeline as P

    if not hasattr(P, "DEFER_PREDICTIONS"):
        print("error: this tree has no deferral: git apply results/bench/deferred-means/deferred.patch", file=sys.stderr)
        return 2
    P.DEFER_PREDICTIONS = argv[0] == "on"
    sys.argv = [argv[1], *argv[2:]]
    code = 0
    try:
        runpy.run_path(argv[1], run_name="__main__")
    except SystemExit as e:
        code = int(e.code or 0)
    if "--out" in argv:
        out = Path(argv[argv.index("--out") + 1])
        for f in [out / "timing.json", *out.glob("training-*.json")]:
            if f.exists():
                f.write_text(json.dumps(dict(json.loads(f.read_text()), deferred=P.DEFER_PREDICTIONS), indent=1) + "\n")
    return code


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
