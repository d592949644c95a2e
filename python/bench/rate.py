"""Lockstep rate of Python controllers against the real plant (docs/performance.md).

    python python/bench/rate.py [--rounds 3] [--seconds 10] [--cosim target/release]

For each law (the joint PD example, and a trivial law that returns zero torque) and each
waiting strategy, runs `cosim-plant` and the controller as two processes over iceoryx2 on
configs/paper.toml (horizontal plane: zero torque keeps the arm at rest), `rounds` times,
interleaved, and prints the median steps per second of the plant's wall-clock time
(summary.json: steps / wall_time_s) with the range.
"""

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]

TRIVIAL = """
import sys
from cosim_controller import serve
def build(model, params):
    zero = [0.0] * model.dof
    return lambda step, t, q, qd: zero
sys.exit(serve("zero", build))
"""


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--cosim", default=str(ROOT / "target/release"))
    a = ap.parse_args()
    bindir = Path(a.cosim)
    tmp = Path(tempfile.mkdtemp(prefix="cosim-py-rate-"))
    cfg = tmp / "paper.toml"
    text = (ROOT / "configs/paper.toml").read_text()
    cfg.write_text(text.replace("duration = 2.0", f"duration = {a.seconds}", 1))
    trivial = tmp / "zero.py"
    trivial.write_text(TRIVIAL)
    laws = {"joint-pd example": [str(ROOT / "python/examples/joint_pd.py")], "zero torque": [str(trivial)]}
    env = dict(os.environ, COSIM_BIN=str(bindir / "cosim"))
    rates = {}
    count = 0
    for r in range(a.rounds):
        for law, script in laws.items():
            for wait in ("block", "hybrid", "spin"):
                count += 1
                run = f"pyrate-{os.getpid()}-{count}"
                out = tmp / run
                plant = subprocess.Popen([str(bindir / "cosim-plant"), "--run", run, "--config", str(cfg),
                                          "--out", str(out), "--wait", wait],
                                         stderr=subprocess.PIPE, text=True)
                ctrl = subprocess.run([sys.executable, *script, "--run", run, "--config", str(cfg),
                                       "--wait", wait], env=env, capture_output=True, text=True)
                _, plant_err = plant.communicate()
                if ctrl.returncode or plant.returncode:
                    sys.exit(f"{law}/{wait}: failed:\n{plant_err}{ctrl.stderr}")
                s = json.loads((out / "summary.json").read_text())
                rates.setdefault((law, wait), []).append(s["steps"] / s["wall_time_s"])
    print("| law | wait | steps/s, median | range |")
    print("|---|---|---:|---|")
    for (law, wait), v in rates.items():
        print(f"| {law} | {wait} | {statistics.median(v):,.0f} | {min(v):,.0f}–{max(v):,.0f} |")


if __name__ == "__main__":
    main()
