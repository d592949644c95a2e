//! `output.mcap = true`: `log.mcap` beside `log.csv`, read back with Foxglove's MCAP reader
//! and compared value by value with the log, with the robot description and link transforms
//! checked against the plant's own task positions.

mod common;

use std::collections::BTreeMap;

use common::*;
use nalgebra::{Quaternion, UnitQuaternion, Vector3};
use serde_json::Value;

/// Messages by topic, each with its log time.
type Topics = BTreeMap<String, Vec<(u64, Value)>>;

/// The messages of an MCAP file by topic, the file's summary and its bytes.
fn read_mcap(path: &std::path::Path) -> (Topics, mcap::Summary, Vec<u8>) {
    let bytes = read(path);
    let mut topics = Topics::new();
    for m in mcap::MessageStream::new(&bytes).expect("an MCAP file") {
        let m = m.expect("a readable message");
        assert_eq!(m.channel.message_encoding, "json");
        let schema = m
            .channel
            .schema
            .as_ref()
            .expect("every channel has a schema");
        assert_eq!(schema.encoding, "jsonschema");
        let v: Value = serde_json::from_slice(&m.data).expect("JSON");
        topics
            .entry(m.channel.topic.clone())
            .or_default()
            .push((m.log_time, v));
    }
    let summary = mcap::Summary::read(&bytes)
        .expect("a summary")
        .expect("a finished file");
    (topics, summary, bytes)
}

/// The panda configuration with its URDF path made absolute and `extra` appended.
fn panda_config(dir: &std::path::Path, extra: &str) -> std::path::PathBuf {
    let text = std::fs::read_to_string(workspace().join("configs/panda.toml")).unwrap();
    let urdf = workspace().join("models/panda_like.urdf");
    let text = text.replace("../models/panda_like.urdf", urdf.to_str().unwrap());
    let p = dir.join("panda.toml");
    std::fs::write(&p, format!("{text}\n{extra}\n")).unwrap();
    p
}

/// Every number of `msg[field]` against the log's columns `field1`, `field2`, … of `row`.
fn same_as_log(
    msg: &Value,
    field: &str,
    row: &[f64],
    table: &cosim_plant::output::LogTable,
    step: u64,
) -> usize {
    let values = msg[field]
        .as_array()
        .unwrap_or_else(|| panic!("{field} is an array"));
    assert_eq!(
        values.len(),
        table.count(field),
        "step {step}: {field} length"
    );
    for (i, v) in values.iter().enumerate() {
        let col = table.column(&format!("{field}{}", i + 1)).unwrap();
        // JSON has no NaN: serde_json writes it as null.
        let x = match v {
            Value::Null => f64::NAN,
            v => v
                .as_f64()
                .unwrap_or_else(|| panic!("step {step}: {field}[{i}] = {v}")),
        };
        assert!(
            x == row[col] || (x.is_nan() && row[col].is_nan()),
            "step {step}: {field}[{i}] is {x} in log.mcap, {} in log.csv",
            row[col]
        );
    }
    values.len()
}

#[test]
fn a_panda_run_writes_an_mcap_holding_every_value_of_its_log_and_the_arm_that_made_them() {
    let (dir, id) = scratch("mcap-panda");
    let config = panda_config(&dir, "[output]\nmcap = true");
    let out = dir.join("out");
    let o = run_cmd(&config, "reconstruct", &out, "ipc", &id);
    assert!(o.status.success(), "{}", stderr(&o));
    let table = cosim_plant::output::read_log(&out.join("log.csv")).unwrap();
    let (topics, summary, bytes) = read_mcap(&out.join("log.mcap"));
    let rows = table.rows.len();
    assert_eq!(rows, 3000, "3 s at 1 kHz");
    for topic in ["/joint_states", "/task", "/controller", "/tf"] {
        assert_eq!(topics[topic].len(), rows, "{topic}: one message per row");
    }
    let step_col = table.column("step").unwrap();
    let (p1, p2, p3) = (
        table.column("p1").unwrap(),
        table.column("p2").unwrap(),
        table.column("p3").unwrap(),
    );
    let mut compared = 0;
    for (k, row) in table.rows.iter().enumerate() {
        let step = row[step_col] as u64;
        let (t_js, js) = &topics["/joint_states"][k];
        let (t_task, task) = &topics["/task"][k];
        let (_, ctrl) = &topics["/controller"][k];
        // Simulated time, step k × dt exactly.
        assert_eq!(*t_js, step * 1_000_000, "step {step}: log time");
        assert_eq!(t_js, t_task);
        assert_eq!(js["step"].as_u64(), Some(step));
        assert_eq!(js["t"].as_f64(), Some(row[table.column("t").unwrap()]));
        for f in ["q", "qd", "tau_raw", "tau_cmd", "tau"] {
            compared += same_as_log(js, f, row, &table, step);
        }
        for f in ["p", "p_d", "v", "v_d", "vnull", "vnull_d"] {
            compared += same_as_log(task, f, row, &table, step);
        }
        let sat = row[table.column("saturated").unwrap()] as u64;
        assert_eq!(js["saturated"].as_u64(), Some(sat), "step {step}");
        for (i, a) in js["at_limit"].as_array().unwrap().iter().enumerate() {
            assert_eq!(
                a.as_bool(),
                Some(sat & (1 << i) != 0),
                "step {step}: at_limit[{i}]"
            );
        }
        assert_eq!(
            ctrl["task_not_held"].as_bool().map(f64::from),
            Some(row[table.column("task_not_held").unwrap()])
        );
        assert_eq!(
            ctrl["task_residual"].as_f64(),
            Some(row[table.column("task_residual").unwrap()])
        );
        compared += 4;

        // The transforms, composed from the base to the tip, put the tip where the plant's
        // forward kinematics did (its logged task position).
        let (t_tf, tf) = &topics["/tf"][k];
        assert_eq!(t_tf, t_js);
        let list = tf["transforms"].as_array().unwrap();
        assert_eq!(list.len(), 8, "7 joints and the tip");
        let (mut rot, mut pos) = (UnitQuaternion::identity(), Vector3::zeros());
        let mut frame = "base".to_string();
        for tr in list {
            assert_eq!(tr["parent_frame_id"].as_str(), Some(frame.as_str()));
            frame = tr["child_frame_id"].as_str().unwrap().to_string();
            let f = |v: &Value, k: &str| v[k].as_f64().unwrap();
            let (t, q) = (&tr["translation"], &tr["rotation"]);
            let local = Vector3::new(f(t, "x"), f(t, "y"), f(t, "z"));
            pos += rot * local;
            rot *= UnitQuaternion::from_quaternion(Quaternion::new(
                f(q, "w"),
                f(q, "x"),
                f(q, "y"),
                f(q, "z"),
            ));
        }
        assert_eq!(frame, "tip");
        let logged = Vector3::new(row[p1], row[p2], row[p3]);
        assert!(
            (pos - logged).norm() < 1e-12,
            "step {step}: tip {pos} from /tf, {logged} in log.csv"
        );
    }
    assert_eq!(compared, rows * (5 * 7 + 4 * 3 + 2 * 4 + 4));

    // The robot description: on its topic and attached, the same URDF, naming the frames of
    // /tf, and readable into a 7-joint chain from base to tip.
    let desc = &topics["/robot_description"];
    assert_eq!(desc.len(), 1);
    assert_eq!(desc[0].0, 0);
    let urdf = desc[0].1["data"].as_str().unwrap().to_string();
    let index = summary
        .attachment_indexes
        .iter()
        .find(|a| a.name == "robot.urdf")
        .expect("robot.urdf attached");
    let attached = mcap::read::attachment(&bytes, index).unwrap();
    assert_eq!(attached.data.as_ref(), urdf.as_bytes());
    for frame in ["base", "link1", "link7", "tip"] {
        assert!(urdf.contains(&format!("<link name=\"{frame}\"")), "{frame}");
    }
    let back = cosim_common::formats::urdf::from_str(
        &urdf,
        std::path::Path::new("robot.urdf"),
        &cosim_common::formats::urdf::UrdfChain {
            base: "base",
            tip: "tip",
            task: cosim_common::physics::model::TaskSpace::Position,
            gravity: Vector3::new(0.0, 0.0, -9.81),
        },
    )
    .unwrap();
    assert_eq!(back.dof(), 7);
    assert!(summary
        .attachment_indexes
        .iter()
        .any(|a| a.name == "model.json"));
    let meta = summary
        .metadata_indexes
        .iter()
        .find(|m| m.name == "cosim")
        .expect("cosim metadata");
    let meta = mcap::read::metadata(&bytes, meta).unwrap();
    assert_eq!(meta.metadata["run"], id);
    assert_eq!(meta.metadata["dt_ns"], "1000000");
    // Scene: the tip and its target at every row, and the paths drawn piece by piece.
    let scene = &topics["/scene"];
    assert!(scene.len() >= rows);
    let pieces = scene
        .iter()
        .flat_map(|(_, s)| s["entities"].as_array().unwrap().clone())
        .filter(|e| e["id"].as_str().unwrap().starts_with("paths/"))
        .count();
    assert_eq!(pieces, rows.div_ceil(100), "a piece per 100 rows");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn a_run_that_fails_keeps_a_finished_mcap_with_the_rows_its_log_has() {
    let (dir, id) = scratch("mcap-fail");
    // The paper arm at 2 rad/s at most: the circle makes it "diverge" early.
    let config = config_with(
        &dir,
        &[
            ("max_joint_velocity = 1e4", "max_joint_velocity = 2.0"),
            ("log_every = 1 ", "log_every = 3 "),
            ("mcap = false", "mcap = true"),
        ],
    );
    let out = dir.join("out");
    let o = run_cmd(&config, "clip", &out, "in-process", &id);
    assert!(!o.status.success(), "the run should fail");
    let table = cosim_plant::output::read_log(&out.join("log.csv")).unwrap();
    assert!(!table.rows.is_empty() && table.rows.len() < 2000 / 3);
    let (topics, summary, _) = read_mcap(&out.join("log.mcap"));
    let steps: Vec<u64> = topics["/joint_states"]
        .iter()
        .map(|(_, m)| m["step"].as_u64().unwrap())
        .collect();
    let step_col = table.column("step").unwrap();
    let logged: Vec<u64> = table.rows.iter().map(|r| r[step_col] as u64).collect();
    assert_eq!(steps, logged, "the same rows, every third step");
    assert!(steps.iter().all(|s| s % 3 == 0));
    assert_eq!(
        summary.stats.map(|s| s.message_count as usize),
        Some(topics.values().map(Vec::len).sum()),
    );
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn steps_without_a_valid_command_read_back_as_null_where_the_log_has_nan() {
    let (dir, id) = scratch("mcap-lost");
    let config = config_with(&dir, &[("mcap = false", "mcap = true")]);
    let mut text = std::fs::read_to_string(&config).unwrap();
    text.push_str("\n[effects]\nloss = 0.05\nseed = 7\n");
    std::fs::write(&config, text).unwrap();
    let out = dir.join("out");
    let o = run_cmd(&config, "reconstruct", &out, "in-process", &id);
    assert!(o.status.success(), "{}", stderr(&o));
    let table = cosim_plant::output::read_log(&out.join("log.csv")).unwrap();
    let (topics, _, _) = read_mcap(&out.join("log.mcap"));
    let tau_cmd1 = table.column("tau_cmd1").unwrap();
    let lost = table.rows.iter().filter(|r| r[tau_cmd1].is_nan()).count();
    assert!(lost > 20, "about 5 % of 2000 steps lost, got {lost}");
    let mut nulls = 0;
    for (k, row) in table.rows.iter().enumerate() {
        let (js, task) = (&topics["/joint_states"][k].1, &topics["/task"][k].1);
        for f in ["q", "qd", "tau_raw", "tau_cmd", "tau"] {
            same_as_log(js, f, row, &table, k as u64);
        }
        for f in ["p", "p_d", "v", "v_d", "vnull", "vnull_d"] {
            same_as_log(task, f, row, &table, k as u64);
        }
        nulls += usize::from(js["tau_cmd"][0].is_null());
    }
    assert_eq!(nulls, lost);
    // The scene leaves the missing targets out instead of writing null points.
    for (_, s) in &topics["/scene"] {
        for e in s["entities"].as_array().unwrap() {
            for sph in e["spheres"].as_array().unwrap() {
                assert!(sph["pose"]["position"]["x"].is_f64(), "{sph}");
            }
            for l in e["lines"].as_array().unwrap() {
                assert!(l["points"]
                    .as_array()
                    .unwrap()
                    .iter()
                    .all(|p| p["x"].is_f64()));
            }
        }
    }
    std::fs::remove_dir_all(&dir).ok();
}
