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
        d["joints"][2]["mass"] += 1e-9
        other = Model(d)
        self.assertNotEqual(other.identity, base.identity)
        self.assertEqual(base.differing_parts(other.part_digests),
                         ["body 3 mass, centre of mass or inertia"])
        self.assertIsNone(base.differing_parts([]))

    def test_a_description_of_another_schema_is_refused_by_name(self):
        with self.assertRaisesRegex(ModelError, "schema"):
            Model({"schema": "urdf"})
        with self.assertRaisesRegex(ModelError, "not a cosim-model-1"):
            Model({"schema": "cosim-model-1"})


class Wire(unittest.TestCase):
    def test_layout_is_the_docs(self):
        self.assertEqual(ctypes.sizeof(wire.PlantState), 440)
        self.assertEqual(ctypes.sizeof(wire.JointCommand), 552)
        self.assertEqual(wire.JointCommand.task_residual.offset, 544)
        self.assertEqual(wire.JointCommand.vnull_d.offset, 416)

    def test_tag_is_the_sha1_prefix(self):
        # SHA-1 of eight zero bytes: 05fe405753166f12...
        self.assertEqual(wire.tag(0), int.from_bytes(bytes.fromhex("05fe405753166f12"), "little"))
        c = 0x0123456789ABCDEF
        self.assertEqual(wire.tag(c).to_bytes(8, "little"),
                         hashlib.sha1(c.to_bytes(8, "little")).digest()[:8])

    def test_a_hello_carries_digests_and_name_where_the_doc_says(self):
        h = wire.Header(protocol=3, dof=3)
        c = wire.command_hello(h, [0xAABBCCDD, 0x11223344, 5], "py-law")
        self.assertEqual(c.header.kind, wire.HELLO)
        first = ctypes.c_uint64.from_buffer_copy(bytes(c.tau)[:8]).value
        self.assertEqual(first, 3 | (0xAABBCCDD << 32))
        self.assertEqual(bytes(c.p_d)[:7], b"py-law\0")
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
        # Step 11 at 1 ms is one of the steps where the two roundings differ (protocol.md, §5).
        self.assertEqual(step_time(11, 1_000_000), 11 * (1_000_000 * 1e-9))
        self.assertNotEqual(step_time(11, 1_000_000), (11 * 1_000_000) * 1e-9)


if __name__ == "__main__":
    unittest.main()
