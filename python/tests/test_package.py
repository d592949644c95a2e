"""Unit tests of the cosim_controller package against independent derivations: the protocol
doc's test vectors, the digests the Rust side writes into model.json, SHA-1, finite
differences of the potential and kinetic energy.

Needs ``COSIM_BIN`` (the ``cosim`` binary) to print the shipped models; run from the
repository root: ``COSIM_BIN=target/release/cosim python -m unittest discover -s python/tests``.
"""

import ctypes
import hashlib
import json
import math
import os
import re
import subprocess
import time
import unittest
from pathlib import Path

from cosim_controller import Model, ModelError, ParamError, Params
from cosim_controller import wire

ROOT = Path(__file__).resolve().parents[2]


def cosim_model(config: str) -> str:
    cosim = os.environ.get("COSIM_BIN")
    if not cosim:
        raise unittest.SkipTest("COSIM_BIN is not set")
    return subprocess.run(
        [cosim, "model", "--config", str(ROOT / config)], check=True, capture_output=True, text=True
    ).stdout


class Identity(unittest.TestCase):
    def test_the_protocol_docs_test_vectors_are_what_the_package_computes(self):
        doc = (ROOT / "docs/protocol.md").read_text(encoding="utf-8")
        vectors = re.findall(r"\| `(configs/[\w.-]+\.toml)` \| `(0x[0-9a-f]{16})` \|", doc)
        self.assertGreaterEqual(len(vectors), 5, "the doc's table of test vectors")
        for config, identity in vectors:
            with self.subTest(config=config):
                m = Model.from_json(cosim_model(config))
                self.assertEqual(f"{m.identity:#018x}", identity)

    def test_part_digests_equal_the_ones_the_plant_side_computes(self):
        for config in ("configs/paper.toml", "configs/panda-pose.toml"):
            text = cosim_model(config)
            rust = json.loads(text)["parts"]
            m = Model.from_json(text)
            self.assertEqual([f"{d:#010x}" for d in m.part_digests], [p["digest"] for p in rust])
            self.assertEqual(m.part_names, [p["part"] for p in rust])

    def test_a_changed_field_changes_the_identity_and_is_named(self):
        d = json.loads(cosim_model("configs/planar-4r.toml"))
        base = Model(d)
        del d["identity"]
        d["joints"][2]["mass"] += 1e-9
        other = Model(d)
        self.assertNotEqual(other.identity, base.identity)
        self.assertEqual(base.differing_parts(other.part_digests),
                         ["body 3 mass, centre of mass or inertia"])
        self.assertIsNone(base.differing_parts([]))

    def test_removing_the_torque_limits_gives_the_identity_cosim_computes(self):
        with_limits = Model.from_json(cosim_model("configs/planar-4r.toml"))
        cosim = os.environ["COSIM_BIN"]
        without = subprocess.run(
            [cosim, "model", "--config", str(ROOT / "configs/planar-4r.toml"), "--no-torque-limits"],
            check=True, capture_output=True, text=True).stdout
        self.assertEqual(with_limits.without_torque_limits().identity, Model.from_json(without).identity)
        self.assertNotEqual(with_limits.identity, Model.from_json(without).identity)

    def test_a_description_whose_numbers_do_not_give_its_identity_is_refused(self):
        d = json.loads(cosim_model("configs/planar-4r.toml"))
        d["gravity"][2] = -9.8
        with self.assertRaisesRegex(ModelError, "identity computed from its numbers"):
            Model(d)

    def test_a_description_of_another_schema_is_refused_by_name(self):
        with self.assertRaisesRegex(ModelError, "schema"):
            Model({"schema": "urdf"})
        with self.assertRaisesRegex(ModelError, "not a cosim-model-1"):
            Model({"schema": "cosim-model-1"})
        with self.assertRaisesRegex(ModelError, "not JSON"):
            Model.from_json("{", source="m.json")
        with self.assertRaisesRegex(ModelError, "not a JSON object"):
            Model.from_json("[1, 2]")
        with self.assertRaisesRegex(ModelError, "cannot be read"):
            Model.from_file("/nonexistent/model.json")


class Wire(unittest.TestCase):
    def test_layout_is_the_docs(self):
        self.assertEqual(ctypes.sizeof(wire.PlantState), 440)
        self.assertEqual(ctypes.sizeof(wire.JointCommand), 568)
        self.assertEqual(wire.JointCommand.task_residual.offset, 544)
        self.assertEqual(wire.JointCommand.task_scale.offset, 552)
        self.assertEqual(wire.JointCommand.iterations.offset, 560)
        self.assertEqual(wire.JointCommand.compute_ns.offset, 564)
        self.assertEqual(wire.JointCommand.vnull_d.offset, 416)

    def test_tag_is_the_sha1_prefix(self):
        # SHA-1 of eight zero bytes: 05fe405753166f12...
        self.assertEqual(wire.tag(0), int.from_bytes(bytes.fromhex("05fe405753166f12"), "little"))
        # SHA-1 of 01 00 00 00 00 00 00 00: 3da89ee273be13437e7ecf760f3fbd4dc0e8d1fe
        self.assertEqual(wire.tag(1), int.from_bytes(bytes.fromhex("3da89ee273be1343"), "little"))

    def test_a_hello_carries_digests_and_name_where_the_doc_says(self):
        h = wire.Header(protocol=3, dof=3)
        c = wire.command_hello(h, [0xAABBCCDD, 0x11223344, 5], "py-law")
        self.assertEqual(c.header.kind, wire.HELLO)
        raw = bytes(c)
        # tau at 64: count 3, then the digests; the name at p_d, offset 320.
        self.assertEqual(raw[64:80], bytes.fromhex("03000000ddccbbaa4433221105000000"))
        self.assertEqual(raw[320:327], b"py-law\0")
        # 4 * 16 + 3 digests fill tau (32 words), tau_raw (32) and run on into vnull_d at 416.
        many = list(range(1, 68))
        big = bytes(wire.command_hello(h, many, "x"))
        words = [int.from_bytes(big[o:o + 4], "little") for o in range(64, 320, 4)]
        self.assertEqual(words, [67] + many[:63])
        self.assertEqual([int.from_bytes(big[o:o + 4], "little") for o in range(416, 432, 4)],
                         many[63:67])
        self.assertEqual(big[432:436], bytes(4))
        self.assertEqual(wire.unpack_digests([c.tau, c.tau_raw, c.vnull_d]), [0xAABBCCDD, 0x11223344, 5])
        self.assertEqual(wire.unpack_text([c.p_d, c.v_d]), "py-law")
        long = wire.command_hello(h, [], "é" * 80)
        name = wire.unpack_text([long.p_d, long.v_d])
        self.assertTrue(len(name.encode()) <= 95 and set(name) == {"é"})
        a = wire.command_abort(h, 7, "controller: stopped")
        self.assertEqual((a.header.kind, a.header.step), (wire.ABORT, 7))
        self.assertEqual(wire.unpack_text([a.tau, a.tau_raw]), "controller: stopped")


class Kinematics(unittest.TestCase):
    """g(q) and M_ii(q) against finite differences of the potential and kinetic energy."""

    def setUp(self):
        self.models = [Model.from_json(cosim_model(c)) for c in ("configs/planar-4r.toml", "configs/panda.toml")]

    def test_gravity_torque_is_the_gradient_of_the_potential_energy(self):
        for m in self.models:
            q = [0.3 - 0.2 * i for i in range(m.dof)]

            def potential(q):
                fr, _ = m.frames(q)
                return -sum(j.mass * sum(g * c for g, c in zip(m.gravity, f[3])) for j, f in zip(m.joints, fr))

            g = m.gravity_torque(q)
            h = 1e-6
            for i in range(m.dof):
                qp, qm = list(q), list(q)
                qp[i] += h
                qm[i] -= h
                fd = (potential(qp) - potential(qm)) / (2 * h)
                self.assertAlmostEqual(g[i], fd, delta=1e-6 * (1 + abs(fd)))

    def test_the_mass_matrix_diagonal_is_twice_the_kinetic_energy_of_a_unit_joint_speed(self):
        for m in self.models:
            q = [0.1 + 0.25 * i for i in range(m.dof)]
            diag = m.mass_matrix_diagonal(q)
            h = 1e-6
            for i in range(m.dof):
                qp, qm = list(q), list(q)
                qp[i] += h
                qm[i] -= h
                fp, _ = m.frames(qp)
                fm, _ = m.frames(qm)
                f0, _ = m.frames(q)
                e = 0.0
                for j, (a, b, c) in enumerate(zip(fp, fm, f0)):
                    v = [(x - y) / (2 * h) for x, y in zip(a[3], b[3])]
                    # Angular velocity: (dR/dt) R^T is the cross-product matrix of w.
                    dr = [[(a[0][r][k] - b[0][r][k]) / (2 * h) for k in range(3)] for r in range(3)]
                    rt = [[c[0][k][r] for k in range(3)] for r in range(3)]
                    w_hat = [[sum(dr[r][k] * rt[k][s] for k in range(3)) for s in range(3)] for r in range(3)]
                    w = (w_hat[2][1], w_hat[0][2], w_hat[1][0])
                    # Body inertia in the world frame: R I R^T.
                    body = m.joints[j]
                    wb = [sum(c[0][k][r] * w[k] for k in range(3)) for r in range(3)]
                    iw = [sum(body.inertia[r][k] * wb[k] for k in range(3)) for r in range(3)]
                    e += body.mass * sum(x * x for x in v) + sum(x * y for x, y in zip(wb, iw))
                self.assertAlmostEqual(diag[i], e, delta=1e-5 * (1 + abs(e)))


class FakeLink:
    """A scripted plant: hands out states in batches and keeps what the controller sends."""

    def __init__(self, batches):
        self.batches = [list(b) for b in batches]
        self.sent = []

    def recv(self, deadline):
        if not self.batches:
            raise AssertionError("the controller waited past the script")
        return self.batches[0].pop(0) if self.batches[0] else self._next()

    def _next(self):
        self.batches.pop(0)
        return self.recv(0)

    def try_recv(self):
        return self.batches[0].pop(0) if self.batches and self.batches[0] else None

    def send(self, cmd):
        c = wire.JointCommand()
        ctypes.memmove(ctypes.addressof(c), ctypes.addressof(cmd), ctypes.sizeof(c))
        self.sent.append(c)

    def check_plant_now(self):
        pass


class Loop(unittest.TestCase):
    """run() against a scripted plant: repeated Hellos, foreign states, queued states, End."""

    P = 0x5EED

    def setUp(self):
        self.model = Model.from_json(cosim_model("configs/paper.toml"))
        from cosim_controller import Runtime

        self.rt = Runtime(self.model, lambda k, t, q, qd: [q[0] + k, 0.0, 0.0], "test-law", 1_000_000)

    def state(self, kind, step, run_token=None, tag=None, q0=0.0):
        s = wire.PlantState()
        h = s.header
        h.protocol, h.kind, h.step, h.dof, h.task_dim = wire.PROTOCOL_VERSION, kind, step, 3, 2
        h.dt_ns, h.model_hash = 1_000_000, self.model.identity
        h.run_token = self.P if run_token is None else run_token
        h.controller_token = wire.tag(self.rt.token) if tag is None else tag
        s.q[0] = q0
        if kind == wire.HELLO:
            wire.pack_digests(self.model.part_digests, [s.q, s.qd, s.tau_applied])
        return s

    def test_hellos_are_answered_foreign_states_skipped_and_the_newest_step_answered(self):
        from cosim_controller import run

        link = FakeLink([
            [self.state(wire.HELLO, 0, tag=0)],
            [self.state(wire.HELLO, 0, tag=0), self.state(wire.STEP, 0, run_token=7)],
            [self.state(wire.STEP, 0, q0=0.5)],
            # Two queued states: only the newer is answered.
            [self.state(wire.STEP, 1, q0=1.0), self.state(wire.STEP, 2, q0=2.0)],
            [self.state(wire.END, 3)],
        ])
        self.assertEqual(run(self.rt, link, 1.0, 1.0), 2)
        kinds = [(c.header.kind, c.header.step) for c in link.sent]
        self.assertEqual(kinds, [(wire.HELLO, 0), (wire.HELLO, 0), (wire.STEP, 0), (wire.STEP, 2), (wire.END, 3)])
        for c in link.sent:
            self.assertEqual((c.header.run_token, c.header.controller_token), (self.P, self.rt.token))
        self.assertEqual(link.sent[2].tau[0], 0.5)
        self.assertEqual(link.sent[3].tau[0], 4.0)
        self.assertEqual(self.rt.foreign, 1)
        self.assertEqual(wire.unpack_text([link.sent[0].p_d, link.sent[0].v_d]), "test-law")

    def test_a_late_plant_is_announced_once_and_still_awaited(self):
        from cosim_controller import run
        from cosim_controller.link import Timeout

        class Late(FakeLink):
            run, plant_node = "r", "cosim/r/plant"
            waited = False

            def recv(self, deadline):
                if not self.waited:
                    self.waited = True
                    raise Timeout("nothing within the first second")
                return super().recv(deadline)

        notices = []
        link = Late([[self.state(wire.HELLO, 0, tag=0)], [self.state(wire.END, 0)]])
        self.assertEqual(run(self.rt, link, 5.0, 1.0, lambda: notices.append(1)), 0)
        self.assertEqual(notices, [1])

        class Silent(Late):
            def recv(self, deadline):
                time.sleep(max(0.0, deadline - time.monotonic()))
                raise Timeout("nothing")

        notices.clear()
        with self.assertRaisesRegex(Timeout, r"no message from the plant \(cosim/r/plant\) within 1\.[2-9]"):
            run(self.rt, Silent([]), 1.2, 1.0, lambda: notices.append(1))
        self.assertEqual(notices, [1])

    def test_a_laws_allocation_report_and_compute_time_reach_the_command(self):
        from cosim_controller import Command, ControllerError, Runtime, run

        def law(k, t, q, qd):
            time.sleep(0.002)
            return Command(tau=[1.0, 2.0, 3.0], task_scale=0.25, iterations=3)

        rt = Runtime(self.model, law, "allocating", 1_000_000)
        self.rt = rt
        link = FakeLink([[self.state(wire.HELLO, 0, tag=0)], [self.state(wire.STEP, 0)], [self.state(wire.END, 1)]])
        self.assertEqual(run(rt, link, 1.0, 1.0), 1)
        c = link.sent[1]
        self.assertEqual((c.header.kind, c.task_scale, c.iterations), (wire.STEP, 0.25, 3))
        self.assertGreaterEqual(c.compute_ns, 2_000_000)
        # A plain torque keeps the whole task.
        self.rt = Runtime(self.model, lambda k, t, q, qd: [0.0, 0.0, 0.0], "plain", 1_000_000)
        link = FakeLink([[self.state(wire.HELLO, 0, tag=0)], [self.state(wire.STEP, 0)], [self.state(wire.END, 1)]])
        run(self.rt, link, 1.0, 1.0)
        self.assertEqual((link.sent[1].task_scale, link.sent[1].iterations), (1.0, 0))
        # A scale outside [0, 1] is the law's error, named before anything is sent.
        for bad in (1.5, -0.1, float("nan")):
            self.rt = Runtime(self.model, lambda k, t, q, qd, s=bad: Command(tau=[0.0] * 3, task_scale=s), "bad", 1_000_000)
            link = FakeLink([[self.state(wire.HELLO, 0, tag=0)], [self.state(wire.STEP, 0)]])
            with self.assertRaisesRegex(ControllerError, "task scale"):
                run(self.rt, link, 1.0, 1.0)
            self.assertTrue(all(c.header.kind != wire.STEP for c in link.sent))

    def test_targets_of_the_wrong_length_are_refused_before_anything_is_sent(self):
        from cosim_controller import Command, ControllerError, Runtime, run

        m, n = self.model.task_dim, self.model.dof
        for name, length in (("p_d", 9), ("p_d", m + 1), ("v_d", max(m - 1, 1)), ("vnull_d", n)):
            self.rt = Runtime(self.model, lambda k, t, q, qd, a={name: [0.5] * length}: Command(tau=[0.0] * n, **a),
                              "long", 1_000_000)
            link = FakeLink([[self.state(wire.HELLO, 0, tag=0)], [self.state(wire.STEP, 0)]])
            with self.assertRaisesRegex(ControllerError, f"Command.{name} has {length} values"):
                run(self.rt, link, 1.0, 1.0)
            self.assertTrue(all(c.header.kind != wire.STEP for c in link.sent))
        # One value per coordinate, or none, is sent as given.
        self.rt = Runtime(self.model, lambda k, t, q, qd: Command(tau=[0.0] * n, p_d=[0.25] * m, vnull_d=[0.5] * (n - m)),
                          "exact", 1_000_000)
        link = FakeLink([[self.state(wire.HELLO, 0, tag=0)], [self.state(wire.STEP, 0)], [self.state(wire.END, 1)]])
        run(self.rt, link, 1.0, 1.0)
        self.assertEqual(list(link.sent[1].p_d[:m]), [0.25] * m)
        self.assertEqual(list(link.sent[1].vnull_d[:n - m]), [0.5] * (n - m))

    def test_a_state_for_another_controller_ends_the_run(self):
        from cosim_controller import ControllerError, run

        link = FakeLink([[self.state(wire.HELLO, 0, tag=0)], [self.state(wire.STEP, 0, tag=12345)]])
        with self.assertRaisesRegex(ControllerError, "another controller"):
            run(self.rt, link, 1.0, 1.0)

    def test_a_model_mismatch_is_named_and_told_to_the_plant(self):
        from cosim_controller import ControllerError, run

        hello = self.state(wire.HELLO, 0, tag=0)
        hello.header.model_hash ^= 1
        digests = list(self.model.part_digests)
        digests[3] ^= 1  # joint 1 torque limit
        wire.pack_digests(digests, [hello.q, hello.qd, hello.tau_applied])
        link = FakeLink([[hello], [self.state(wire.ABORT, 0)]])
        with self.assertRaisesRegex(ControllerError, "the models differ in joint 1 torque limit"):
            run(self.rt, link, 1.0, 1.0)
        self.assertEqual(link.sent[-1].header.kind, wire.ABORT)


class Parameters(unittest.TestCase):
    def test_an_unknown_or_bad_parameter_is_refused_by_name(self):
        p = Params({"omega": 5.0, "kx": 1}, "c.toml: controller.joint-pd")
        self.assertEqual(p.get("omega", 20.0), 5.0)
        with self.assertRaisesRegex(ParamError, r"c.toml: controller.joint-pd.kx: unknown parameter"):
            p.finish()
        p = Params({"omega": -1.0}, "c.toml: controller.joint-pd")
        with self.assertRaisesRegex(ParamError, r"controller.joint-pd.omega: must be > 0"):
            p.get("omega", 20.0, lambda v: None if v > 0 else "must be > 0")

    def test_step_time_is_the_documented_rounding(self):
        from cosim_controller import step_time
        # Step 11 at 1 ms is one of the steps where the two roundings differ (protocol.md, §5):
        # 11 * (1e6 * 1e-9) is 0.011, (11 * 1e6) * 1e-9 (the log's t) is 0.011000000000000001.
        self.assertEqual(step_time(11, 1_000_000), 0.011)
        self.assertEqual(step_time(1000, 1_000_000), 1.0)



class Flags(unittest.TestCase):
    """The flags the launcher appends, spelled as the plant and the launcher spell them."""

    def parse(self, *extra):
        from cosim_controller.serve import _parser

        return _parser("t").parse_args(["--config", "c.toml", *extra])

    def test_run_and_run_id_name_the_same_flag(self):
        self.assertEqual(self.parse("--run", "r1").run, "r1")
        self.assertEqual(self.parse("--run-id", "r2").run, "r2")

    def test_ipc_is_iceoryx2_and_zenoh_or_in_process_are_refused_by_name(self):
        self.assertEqual(self.parse("--run", "r", "--transport", "ipc").transport, "iceoryx2")
        self.assertEqual(self.parse("--run", "r", "--transport", "IceOryx2").transport, "iceoryx2")
        import contextlib
        import io

        for name, says in [("zenoh", "iceoryx2 only"), ("in-process", "process of its own"), ("tcp", "unknown transport")]:
            err = io.StringIO()
            with self.assertRaises(SystemExit), contextlib.redirect_stderr(err):
                self.parse("--run", "r", "--transport", name)
            self.assertIn(says, err.getvalue(), name)


if __name__ == "__main__":
    unittest.main()
