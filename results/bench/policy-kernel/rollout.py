"""The held preset's rollout timed with the policy kernel on or off (``xsys_jax.learn.policy_kernel``):
``experiments/profile_round.py --no-trace --programs rollout`` in this process, with
``policy_kernel.ENABLED`` set first.

    python results/bench/policy-kernel/rollout.py off OUT/off system.episode_ms=4000
    python results/bench/policy-kernel/rollout.py on OUT/on system.episode_ms=4000

One process per setting, one after the other on one machine; each writes ``OUT/<setting>/timing.json``.
"""

import runpy
import sys
from pathlib import Path

import xsys_jax.learn.policy_kernel as policy_kernel

ROOT = Path(__file__).resolve().parents[3]


def main(argv) -> int:
    if len(argv) < 2 or argv[0] not in ("on", "off"):
        print("usage: rollout.py on|off OUT [key=value ...]", file=sys.stderr)
        return 2
    policy_kernel.ENABLED = argv[0] == "on"
    sys.argv = ["experiments/profile_round.py", *argv[2:], "--no-trace", "--repeats", "5", "--programs", "rollout",
                "--out", argv[1]]
    runpy.run_path(str(ROOT / "experiments" / "profile_round.py"), run_name="__main__")
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
