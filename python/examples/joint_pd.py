"""Gravity-compensated joint PD in Python: the law of examples/joint-pd (Rust), with the same
parameters (``[controller.joint-pd]``), so that both give the same log.

    tau = g(q) + Kp (q_goal - q) - Kd qd

Default gains: Kp = omega^2 M_ii, Kd = 2 omega M_ii with M = M(q_goal), omega = 20 rad/s.
q_goal defaults to the first state the controller receives: the run's initial configuration,
as in the Rust example, unless it takes over mid-run (give q_goal then). The desired
task point logged is the tip position at q_goal. g(q) and M_ii come from model.json through
the package's kinematics; nothing is copied from the plant.

    python joint_pd.py --run ID --config FILE [--wait block] [--model model.json]
"""

import math
import sys

from cosim_controller import Command, serve


def number(x):
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)


def per_joint(n, nonnegative=True):
    def check(v):
        if not isinstance(v, list) or len(v) != n:
            return f"needs {n} entries (one per joint)"
        if not all(number(x) and (x >= 0 or not nonnegative) for x in v):
            return "every entry must be finite" + (" and >= 0" if nonnegative else "")
        return None

    return check


def build(model, params):
    n = model.dof
    omega = params.get("omega", 20.0, lambda v: None if number(v) and v > 0 else "must be finite and > 0")
    kp = params.get("kp", None, per_joint(n))
    kd = params.get("kd", None, per_joint(n))
    q_goal = params.get("q_goal", None, per_joint(n, nonnegative=False))
    gains = {}

    def setup(goal):
        m = model.mass_matrix_diagonal(goal)
        gains["kp"] = [float(x) for x in kp] if kp else [omega * omega * mi for mi in m]
        gains["kd"] = [float(x) for x in kd] if kd else [2.0 * omega * mi for mi in m]
        gains["goal"] = [float(x) for x in goal]
        tip = model.tip_position(goal)
        gains["p_d"] = list(tip[: min(model.task_dim, 3)])

    if q_goal is not None:
        setup(q_goal)

    def compute(step, t, q, qd):
        if not gains:
            setup(q)
        g = model.gravity_torque(q)
        kp_, kd_, goal = gains["kp"], gains["kd"], gains["goal"]
        tau = [g[i] + kp_[i] * (goal[i] - q[i]) - kd_[i] * qd[i] for i in range(n)]
        sat = 0
        for i, (j, x) in enumerate(zip(model.joints, tau)):
            if j.torque_limit is not None and not (j.torque_limit[0] <= x <= j.torque_limit[1]):
                sat |= 1 << i
        return Command(tau=tau, p_d=gains["p_d"], saturated=sat)

    return compute


if __name__ == "__main__":
    sys.exit(serve("joint-pd", build))
