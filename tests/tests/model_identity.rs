//! The model identity of the handshake (docs/protocol.md, section 3.1): the byte layout is
//! implemented here a second time, from the doc and the model's JSON description only (as a
//! controller in another language would), and must give `RobotModel::identity_bytes` to the
//! byte; the doc's test vectors are checked; any accepted change of a model changes it.

use std::path::Path;

use cosim_common::formats::config::RunConfig;
use cosim_common::formats::model_json::ModelDescription;
use cosim_common::msg::{Header, ModelDigests};
use cosim_common::physics::model::{fnv1a, RobotModel};
use cosim_tests::workspace_file;
use serde_json::Value;

const SHIPPED: [&str; 5] = [
    "configs/paper.toml",
    "configs/paper-urdf.toml",
    "configs/planar-4r.toml",
    "configs/panda.toml",
    "configs/panda-pose.toml",
];

fn description(config: &str) -> ModelDescription {
    let cfg = RunConfig::from_file(&workspace_file(config)).unwrap();
    ModelDescription::of(&cfg.model().unwrap(), Some(cfg.dt_ns()))
}

/// The layout of section 3.1, from a model.json value.
fn bytes_from_json(m: &Value) -> Vec<u8> {
    let mut out = b"cosim-model-1\0".to_vec();
    let f =
        |out: &mut Vec<u8>, v: &Value| out.extend_from_slice(&v.as_f64().unwrap().to_le_bytes());
    let all = |out: &mut Vec<u8>, v: &Value| {
        for x in v.as_array().unwrap() {
            match x {
                Value::Array(_) => x.as_array().unwrap().iter().for_each(|y| f(out, y)),
                _ => f(out, x),
            }
        }
    };
    let opt = |out: &mut Vec<u8>, v: &Value, len: usize| {
        if v.is_null() {
            out.push(0);
            out.extend(std::iter::repeat_n(0u8, 8 * len));
        } else {
            out.push(1);
            match v {
                Value::Array(_) => all(out, v),
                _ => f(out, v),
            }
        }
    };
    let joints = m["joints"].as_array().unwrap();
    out.extend_from_slice(&(joints.len() as u32).to_le_bytes());
    for j in joints {
        out.push(match j["kind"].as_str().unwrap() {
            "revolute" => 0,
            "prismatic" => 1,
            k => panic!("kind {k}"),
        });
        all(&mut out, &j["placement"]["rotation"]);
        all(&mut out, &j["placement"]["translation"]);
        all(&mut out, &j["axis"]);
        opt(&mut out, &j["position_limit"], 2);
        opt(&mut out, &j["velocity_limit"], 1);
        f(&mut out, &j["mass"]);
        all(&mut out, &j["com"]);
        all(&mut out, &j["inertia"]);
        opt(&mut out, &j["torque_limit"], 2);
    }
    all(&mut out, &m["tip"]["rotation"]);
    all(&mut out, &m["tip"]["translation"]);
    all(&mut out, &m["gravity"]);
    out.push(match m["task"].as_str().unwrap() {
        "planar" => 0,
        "position" => 1,
        "pose" => 2,
        t => panic!("task {t}"),
    });
    out
}

#[test]
fn fnv1a_gives_the_published_test_vectors() {
    assert_eq!(fnv1a(b""), 0xcbf2_9ce4_8422_2325);
    assert_eq!(fnv1a(b"a"), 0xaf63_dc4c_8601_ec8c);
    assert_eq!(fnv1a(b"foobar"), 0x8594_4171_f739_67e8);
}

#[test]
fn the_layout_from_the_doc_and_the_json_gives_the_identity_of_every_shipped_arm() {
    for config in SHIPPED {
        let d = description(config);
        let json: Value = serde_json::from_str(&d.to_json()).unwrap();
        let model = d.to_model().unwrap();
        let bytes = bytes_from_json(&json);
        assert_eq!(bytes, model.identity_bytes(), "{config}");
        assert_eq!(format!("{:#018x}", fnv1a(&bytes)), d.identity, "{config}");
        // Reading the JSON back gives the same model to the bit.
        let back: ModelDescription = serde_json::from_value(json).unwrap();
        assert_eq!(back.to_model().unwrap().hash(), model.hash(), "{config}");
    }
    // The paper arm from its links and from its URDF is one model.
    assert_eq!(
        description("configs/paper.toml").identity,
        description("configs/paper-urdf.toml").identity
    );
}

#[test]
fn the_test_vectors_in_the_protocol_doc_are_the_identities() {
    let doc = std::fs::read_to_string(workspace_file("docs/protocol.md")).unwrap();
    let mut checked = 0;
    for line in doc.lines() {
        // | `configs/X.toml` | `0x…` |
        let cells: Vec<&str> = line
            .split('|')
            .map(|c| c.trim().trim_matches('`'))
            .collect();
        if cells.len() >= 3 && cells[1].starts_with("configs/") && cells[2].starts_with("0x") {
            assert!(Path::new(&workspace_file(cells[1])).exists(), "{line}");
            assert_eq!(description(cells[1]).identity, cells[2], "{line}");
            checked += 1;
        }
    }
    assert_eq!(
        checked,
        SHIPPED.len(),
        "one vector per shipped configuration"
    );
}

/// The handshake's complaint when a plant of `plant` meets a controller of `controller`.
fn mismatch(plant: &RobotModel, controller: &RobotModel) -> String {
    let (p, c) = (
        Header::for_run(plant, 1_000_000),
        Header::for_run(controller, 1_000_000),
    );
    p.check_peer_hello(
        &ModelDigests::of(plant),
        &c,
        &ModelDigests::of(controller),
        "plant",
        "controller",
    )
    .unwrap_err()
    .to_string()
}

/// The part of the model a path into model.json belongs to, as the mismatch names it.
fn part_of(path: &[String]) -> String {
    match path[0].as_str() {
        "joints" => {
            let i: usize = path[1].parse::<usize>().unwrap() + 1;
            match path[2].as_str() {
                "kind" | "placement" | "axis" => format!("joint {i} kind, placement or axis"),
                "position_limit" | "velocity_limit" => {
                    format!("joint {i} position or velocity limit")
                }
                "mass" | "com" | "inertia" => format!("body {i} mass, centre of mass or inertia"),
                "torque_limit" => format!("joint {i} torque limit"),
                other => panic!("no part for joints.{other}"),
            }
        }
        "tip" => "tip frame".into(),
        "gravity" => "gravity".into(),
        "task" => "task space".into(),
        other => panic!("no part for {other}"),
    }
}

/// Every number of the description, changed by a little (or a limit removed), either makes a
/// model the checks refuse (a rotation that is no longer one) or one with another identity,
/// and the handshake's mismatch names the one part that changed.
#[test]
fn any_accepted_change_of_the_model_changes_its_identity_and_the_mismatch_names_it() {
    let d = description("configs/panda.toml");
    let base_model = d.to_model().unwrap();
    let base = base_model.hash();
    let json: Value = serde_json::to_value(&d).unwrap();
    fn leaves(v: &Value, path: &mut Vec<String>, out: &mut Vec<Vec<String>>) {
        match v {
            Value::Number(_) => out.push(path.clone()),
            Value::Array(a) => a.iter().enumerate().for_each(|(i, x)| {
                path.push(i.to_string());
                leaves(x, path, out);
                path.pop();
            }),
            Value::Object(o) => o.iter().for_each(|(k, x)| {
                path.push(k.clone());
                leaves(x, path, out);
                path.pop();
            }),
            _ => {}
        }
    }
    let mut paths = Vec::new();
    leaves(&json, &mut Vec::new(), &mut paths);
    let (mut changed, mut refused) = (0, 0);
    for p in &paths {
        if ["dof", "task_dim", "dt_ns"].contains(&p[0].as_str()) {
            continue;
        }
        let mut j = json.clone();
        let leaf = p.iter().fold(&mut j, |v, k| match k.parse::<usize>() {
            Ok(i) if v.is_array() => &mut v[i],
            _ => &mut v[k.as_str()],
        });
        let x = leaf.as_f64().unwrap();
        *leaf = Value::from(x + 1e-6 * (1.0 + x.abs()));
        let m: ModelDescription = serde_json::from_value(j).unwrap();
        match m.to_model() {
            Ok(model) => {
                assert_ne!(model.hash(), base, "{}", p.join("."));
                let e = mismatch(&base_model, &model);
                assert!(
                    e.ends_with(&format!("; the models differ in {}", part_of(p))),
                    "{}: {e}",
                    p.join(".")
                );
                changed += 1;
            }
            Err(_) => refused += 1,
        }
    }
    assert!(
        changed > 100 && refused > 0,
        "{changed} changed, {refused} refused"
    );
    // Limits removed, the task and the kind changed.
    let named = |m: &ModelDescription, part: &str| {
        let model = m.to_model().unwrap();
        assert_ne!(model.hash(), base, "{part}");
        let e = mismatch(&base_model, &model);
        assert!(e.ends_with(&format!("differ in {part}")), "{e}");
    };
    let mut m = d.clone();
    m.joints[1].torque_limit = None;
    named(&m, "joint 2 torque limit");
    let mut m = d.clone();
    m.joints[0].position_limit = None;
    named(&m, "joint 1 position or velocity limit");
    let mut m = d.clone();
    m.joints[6].velocity_limit = None;
    named(&m, "joint 7 position or velocity limit");
    // Another task has another task dimension, which the handshake names first.
    let mut m = d.clone();
    m.task = "pose".into();
    let e = mismatch(&base_model, &m.to_model().unwrap());
    assert!(e.starts_with("handshake mismatch on task dimension"), "{e}");
    let mut m = d.clone();
    m.joints[2].kind = "prismatic".into();
    named(&m, "joint 3 kind, placement or axis");
    // Two parts at once are both named, in the model's order.
    let mut m = d.clone();
    m.gravity[2] = -9.7;
    m.joints[3].torque_limit = Some([-10.0, 10.0]);
    named(&m, "joint 4 torque limit, gravity");
    // The names are not part of it.
    let mut m = d.clone();
    m.name = "another".into();
    m.joints[2].name = "elbow".into();
    assert_eq!(m.to_model().unwrap().hash(), base);
}
