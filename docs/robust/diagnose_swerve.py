"""Where the robust swerve loses its liveness: Pr(goal) with the determinacy rule relaxed.

Run: `.venv/bin/python docs/robust/diagnose_swerve.py [--disturbance D] [--episodes E]`.

A diagnosis, not a shield: two of the three variants below are UNSOUND (they trust the
swerve's nominal steering where slip could change it) and exist only to measure how much of
the robust swerve's lost Pr(goal) each part of `mamps.cars.robust.swerve_determined` costs.
Each runs `mamps evaluate` in a fresh interpreter (4A4O, the shield-trained policy, MAMPS
with D2 = D, adversarial slips, seed 0), the rule replaced by monkeypatching there:

- `sound`: the library's rule, unchanged.
- `trust-beside`: also trusted where no object is surely ahead but some may be (objects
  beside the car, at the edge of the half-plane ahead: whether the swerve steers at all).
- `trust-all`: the nominal steering trusted everywhere (what the slip-inflated clearances
  alone cost).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

VARIANTS = ("sound", "trust-beside", "trust-all")

CHILD = """
import sys
import jax.numpy as jnp
from mamps.cars import F32, robust
from mamps.cars.clearances import in_car_frames
from mamps.cli import main

variant, disturbance, episodes, out = sys.argv[1:5]
rule = robust.swerve_determined


def trust_beside(world, state):
    mask, dx, dy, ahead, left = in_car_frames(world, state)
    e = state.slip[:, None] + jnp.concatenate([state.slip, jnp.zeros(world.n_obstacles, F32)])
    return rule(world, state) | ~jnp.any(mask & (ahead > e), axis=1)


if variant == "trust-beside":
    robust.swerve_determined = trust_beside
elif variant == "trust-all":
    robust.swerve_determined = lambda world, state: jnp.ones(world.n_agents, bool)
main([
    "evaluate", "--agents", "4", "--obstacles", "4", "--policy", "maddpg-shielded",
    "--backup", "swerve", "--methods", "mamps", "--disturbance", disturbance,
    "--disturbance-mode", "adversarial", "--episodes", episodes, "--force", "--json", out,
])
"""


def main() -> None:
    """Run the three variants and print their table."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--disturbance", default="0.01", help="D = D2 (default 0.01)")
    parser.add_argument("--episodes", default="64", help="episodes per variant (default 64)")
    args = parser.parse_args()
    print(f"4A4O maddpg-shielded, MAMPS (swerve), D = D2 = {args.disturbance}, adversarial")
    print("| rule | sound | Pr(goal) [95% CI] | Pr(safe) | Pr(stuck) | backup frac. |")
    print("|---|---|---|---|---|---|")
    with tempfile.TemporaryDirectory() as tmp:
        for variant in VARIANTS:
            out = Path(tmp) / f"{variant}.json"
            command = [sys.executable, "-c", CHILD, variant, args.disturbance, args.episodes]
            subprocess.run([*command, str(out)], check=True, stdout=subprocess.DEVNULL)
            r = json.loads(out.read_text())["rows"][0]
            lo, hi = r["pr_goal_ci"]
            print(
                f"| {variant} | {'yes' if variant == 'sound' else 'NO'} "
                f"| {r['pr_goal']:.3f} [{lo:.3f}, {hi:.3f}] | {r['pr_safe']:.3f} "
                f"| {r['pr_stuck']:.3f} | {r['backup_fraction']:.3f} |",
                flush=True,
            )


if __name__ == "__main__":
    main()
