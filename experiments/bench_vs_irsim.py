"""Our env against IR-SIM on the same scene, in one run: `python -m experiments.bench_vs_irsim`.

For each beam count, runs `experiments.bench_irsim` (single process, IR-SIM, needs `pip install
-e ".[bench]"`) and `experiments.bench_env` (N copies under one jitted scan) back to back and prints
both rates and their ratio. Both use a 10 m x 10 m walled arena, 6 random-walk pedestrians
(r 0.25 m), 4 static discs (r 0.4 m), lidar range 3.5 m, reset on collision or after 100 actions.
"""

from __future__ import annotations

import argparse
import subprocess
import sys


def _last_value(cmd: list[str], key: str) -> float:
    out = subprocess.run(cmd, capture_output=True, text=True, check=True).stdout
    for line in reversed(out.splitlines()):
        if line.startswith(key + "="):
            return float(line.split("=", 1)[1])
    raise RuntimeError(f"{' '.join(cmd)} printed no {key}=")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--beams", type=int, nargs="+", default=[36, 180, 360])
    ap.add_argument("--num-envs", type=int, default=4096)
    ap.add_argument("--irsim-steps", type=int, default=2000)
    args = ap.parse_args()
    py = sys.executable
    rows = []
    for b in args.beams:
        ir = _last_value([py, "-m", "experiments.bench_irsim", "--beams", str(b), "--steps", str(args.irsim_steps)],
                         "irsim_steps_per_s")
        ours = _last_value([py, "-m", "experiments.bench_env", "--beams", str(b), "--num-envs", str(args.num_envs)],
                           "env_steps_per_s")
        rows.append((b, ir, ours))
        print(f"beams={b}: irsim {ir:,.0f} steps/s, otd3_jax {ours:,.0f} env steps/s ({args.num_envs} copies), "
              f"ratio {ours / ir:,.0f}x", flush=True)
    print("| beams | IR-SIM steps/s | otd3_jax env steps/s | ratio |\n|---|---|---|---|")
    for b, ir, ours in rows:
        print(f"| {b} | {ir:,.0f} | {ours:,.0f} | {ours / ir:,.0f}x |")


if __name__ == "__main__":
    main()
