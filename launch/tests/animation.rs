//! `output.animation = true` and `cosim paper --animate`: an `arm.gif` beside each run's log,
//! whose frames put the arm where the logged joint angles put it.

mod common;

use common::*;
use cosim_common::formats::config::RunConfig;

/// Frames of a GIF: one graphic control extension (0x21 0xF9 0x04) precedes each image.
/// The number of images in a GIF, found by walking its blocks (a byte pattern searched for
/// would also match inside the compressed image data, whose bytes depend on the picture).
fn gif_frames(bytes: &[u8]) -> usize {
    // Colour table size of a packed-fields byte: 3 · 2^(n+1) bytes when its top bit is set.
    let table = |packed: u8| {
        if packed & 0x80 != 0 {
            3 << ((packed & 0x07) + 1)
        } else {
            0
        }
    };
    // Skips data sub-blocks (a size byte, then that many bytes) up to the empty one.
    let skip_sub_blocks = |mut i: usize| {
        while i < bytes.len() && bytes[i] != 0 {
            i += 1 + bytes[i] as usize;
        }
        i + 1
    };
    let mut i = 13 + table(bytes[10]);
    let mut frames = 0;
    while i < bytes.len() {
        match bytes[i] {
            0x21 => i = skip_sub_blocks(i + 2),
            0x2C => {
                frames += 1;
                i = skip_sub_blocks(i + 10 + table(bytes[i + 9]) + 1);
            }
            0x3B => break,
            other => panic!("not a GIF block at byte {i}: {other:#04x}"),
        }
    }
    frames
}

#[test]
fn an_animated_run_writes_a_gif_whose_frames_put_the_tip_where_the_log_does() {
    let (dir, id) = scratch("anim-run");
    let config = config_with(&dir, &[("animation = false", "animation = true")]);
    let out = dir.join("out");
    let o = run_cmd(&config, "clip", &out, "in-process", &id);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let gif = read(&out.join("arm.gif"));
    assert!(gif.starts_with(b"GIF89a"), "not a GIF");
    // 2 s at 25 frames per second, both ends included.
    assert_eq!(gif_frames(&gif), 51);

    let model = RunConfig::from_file(&config).unwrap().model().unwrap();
    let log = out.join("log.csv");
    let anim = cosim_plant_cli::animation_from_log(&log, "t", &model).unwrap();
    assert_eq!(anim.frames.len(), 51);
    let table = cosim_plant::output::read_log(&log).unwrap();
    let (t, p1, p2, sat) = (
        table.column("t").unwrap(),
        table.column("p1").unwrap(),
        table.column("p2").unwrap(),
        table.column("saturated").unwrap(),
    );
    for f in &anim.frames {
        let row = table
            .rows
            .iter()
            .find(|r| r[t] == f.t)
            .expect("a logged time");
        let tip = f.points.last().unwrap();
        // The plant's task position and forward kinematics at the logged angles agree.
        assert!((tip[0] - row[p1]).abs() < 1e-12 && (tip[1] - row[p2]).abs() < 1e-12);
        assert_eq!(f.saturated, row[sat] as u32);
        assert_eq!(f.points.len(), model.dof() + 1);
    }
    assert!(
        anim.frames.iter().any(|f| f.saturated != 0),
        "clip saturates joint 1"
    );
}

#[test]
fn paper_with_animate_writes_one_per_scenario_and_the_logs_of_paper_without() {
    let (dir, _) = scratch("anim-paper");
    let (with, without) = (dir.join("with"), dir.join("without"));
    for (out, extra) in [(&with, Some("--animate")), (&without, None)] {
        let mut args = vec![
            "paper",
            "--out",
            out.to_str().unwrap(),
            "--transport",
            "in-process",
        ];
        args.extend(extra);
        let o = cosim(&args);
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    }
    for sc in ["nolimit", "clip", "reconstruct"] {
        assert_eq!(
            gif_frames(&read(&with.join(sc).join("arm.gif"))),
            51,
            "{sc}"
        );
        assert!(!without.join(sc).join("arm.gif").exists(), "{sc}");
        assert_logs_equal(
            &with.join(sc).join("log.csv"),
            &without.join(sc).join("log.csv"),
        );
    }
}
