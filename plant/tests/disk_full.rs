//! `log.csv` and `log.mcap` on a disk that fills during the run: each is left readable by a
//! standard reader, with every row it kept whole, and the error names the file.
//!
//! The disk is a real one: a 1 MiB tmpfs mounted for the test (the tests run as root). Where
//! mounting is not permitted the test says so and passes without checking anything.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::Command;

use cosim_common::physics::model::RobotModel;
use cosim_plant::output::{csv_header, CsvLog, McapLog, Recorder, StepRecord, LOG_FILE, MCAP_FILE};

/// At most this many rows are offered to a recorder: a 1 MiB disk holds far fewer of either
/// format, so a recorder that never reports the full disk fails the test instead of looping.
const MAX_ROWS: u64 = 200_000;

/// A tmpfs of `size` mounted on a fresh directory, unmounted (and the directory removed)
/// when dropped.
struct SmallDisk {
    dir: PathBuf,
}

impl SmallDisk {
    /// `None`, with the reason printed, where mounting is not permitted.
    fn mount(name: &str, size: &str) -> Option<Self> {
        let dir =
            std::env::temp_dir().join(format!("cosim-disk-full-{}-{name}", std::process::id()));
        std::fs::create_dir_all(&dir).expect("create the mount point");
        let out = Command::new("mount")
            .args(["-t", "tmpfs", "-o", &format!("size={size}"), "tmpfs"])
            .arg(&dir)
            .output();
        match out {
            Ok(o) if o.status.success() => Some(Self { dir }),
            Ok(o) => {
                skip(&format!(
                    "`mount -t tmpfs` is not permitted here: {}",
                    String::from_utf8_lossy(&o.stderr).trim()
                ));
                let _ = std::fs::remove_dir(&dir);
                None
            }
            Err(e) => {
                skip(&format!("cannot run mount: {e}"));
                let _ = std::fs::remove_dir(&dir);
                None
            }
        }
    }

    fn path(&self, file: &str) -> PathBuf {
        self.dir.join(file)
    }
}

impl Drop for SmallDisk {
    fn drop(&mut self) {
        let _ = Command::new("umount").arg(&self.dir).status();
        let _ = std::fs::remove_dir(&self.dir);
    }
}

/// Step `k` of the paper's 3R arm with values that change every step in all their digits
/// (as a run's do), so that neither format compresses them away.
fn row(k: u64) -> StepRecord {
    let mut r = StepRecord::new(3, 2, 1);
    r.step = k;
    r.t = k as f64 * 1e-3;
    let mut x = k.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
    let mut next = || {
        x ^= x << 13;
        x ^= x >> 7;
        x ^= x << 17;
        (x >> 11) as f64 / (1u64 << 53) as f64 - 0.5
    };
    for arr in [
        &mut r.q,
        &mut r.qd,
        &mut r.tau_raw,
        &mut r.tau_cmd,
        &mut r.tau,
    ] {
        arr[..3].iter_mut().for_each(|v| *v = next());
    }
    for arr in [&mut r.p, &mut r.p_d, &mut r.v, &mut r.v_d] {
        arr[..2].iter_mut().for_each(|v| *v = next());
    }
    r.vnull[0] = next();
    r.vnull_d[0] = next();
    r.task_residual = next();
    r.task_scale = 1.0;
    r.applied_task_residual = next();
    r.applied_null_degradation = next();
    r
}

/// Offers rows 0, 1, … to `rec` until it reports an error, then flushes it; returns the
/// first error (of `record` or of `flush`) and how many rows it took without one.
fn fill(rec: &mut impl Recorder) -> (std::io::Error, u64) {
    let mut taken = 0;
    let mut error = None;
    for k in 0..MAX_ROWS {
        match rec.record(&row(k), true) {
            Ok(()) => taken = k + 1,
            Err(e) => {
                error = Some(e);
                break;
            }
        }
    }
    let flushed = rec.flush();
    let error = error
        .or(flushed.err())
        .unwrap_or_else(|| panic!("the disk did not fill within {MAX_ROWS} rows"));
    (error, taken)
}

/// Bytes the file occupies on its disk, which must not hold a reservation past its end
/// once it is finished.
fn allocated(path: &Path) -> u64 {
    use std::os::unix::fs::MetadataExt;
    std::fs::metadata(path).unwrap().blocks() * 512
}

#[test]
fn log_csv_on_a_disk_that_fills_ends_on_a_whole_row_and_the_error_names_the_file() {
    let Some(disk) = SmallDisk::mount("csv", "1m") else {
        return;
    };
    let path = disk.path(LOG_FILE);
    let mut log = CsvLog::create(&path, 3, 2, 1).unwrap();
    let (error, taken) = fill(&mut log);
    let said = error.to_string();
    assert!(said.contains(&path.display().to_string()), "{said}");
    assert_eq!(error.kind(), std::io::ErrorKind::StorageFull, "{said}");

    let bytes = std::fs::read(&path).unwrap();
    assert!(
        bytes.len() > 512 << 10,
        "{} bytes on a 1 MiB disk",
        bytes.len()
    );
    assert_eq!(bytes.last(), Some(&b'\n'), "the log ends on a whole row");
    let text = String::from_utf8(bytes).unwrap();
    let mut lines = text.lines();
    let header = lines.next().unwrap();
    assert_eq!(header, csv_header(3, 2, 1));
    let columns = header.split(',').count();
    let mut rows = 0u64;
    for (k, line) in lines.enumerate() {
        let cells: Vec<&str> = line.split(',').collect();
        assert_eq!(cells.len(), columns, "row {k}: {line}");
        assert_eq!(cells[0], k.to_string(), "row {k} is step {k}");
        rows += 1;
    }
    assert!(
        rows > 0 && rows <= taken,
        "{rows} rows kept of {taken} taken"
    );
    assert!(
        said.contains(&format!("step {}", rows - 1)),
        "the error names the last row kept, step {}: {said}",
        rows - 1
    );
    eprintln!(
        "log.csv: {rows} rows of {taken} taken, {} bytes: {said}",
        text.len()
    );

    // Nothing more is written after the error: no row after a gap.
    let again = log.record(&row(taken + 1), true);
    assert!(again.is_err(), "a log that lost a row takes no further one");
    log.flush().ok();
    assert_eq!(std::fs::read_to_string(&path).unwrap(), text);
}

#[test]
fn log_mcap_on_a_disk_that_fills_is_finished_with_every_row_it_holds_and_its_summary() {
    let Some(disk) = SmallDisk::mount("mcap", "1m") else {
        return;
    };
    let path = disk.path(MCAP_FILE);
    let model = RobotModel::paper_3r();
    let mut log = McapLog::create(&path, "r1", "disk full", &model, 1_000_000, None).unwrap();
    let (error, taken) = fill(&mut log);
    drop(log);
    let text = error.to_string();
    assert!(text.contains(MCAP_FILE), "{text}");

    let bytes = std::fs::read(&path).unwrap();
    assert!(
        bytes.len() > 512 << 10,
        "{} bytes on a 1 MiB disk",
        bytes.len()
    );
    // A standard reader, from the start to the end: every record reads.
    let mut steps: BTreeMap<String, Vec<u64>> = BTreeMap::new();
    let mut messages = 0u64;
    let mut per_topic: BTreeMap<String, u64> = BTreeMap::new();
    for m in mcap::MessageStream::new(&bytes).unwrap() {
        let m = m.unwrap_or_else(|e| panic!("message {messages}: {e}"));
        messages += 1;
        *per_topic.entry(m.channel.topic.clone()).or_default() += 1;
        let v: serde_json::Value = serde_json::from_slice(&m.data).unwrap();
        if let Some(step) = v.get("step").and_then(serde_json::Value::as_u64) {
            steps.entry(m.channel.topic.clone()).or_default().push(step);
        }
    }
    // The summary and the footer are there, and agree with what was read.
    mcap::read::footer(&bytes).expect("a footer");
    let summary = mcap::Summary::read(&bytes)
        .expect("a summary that reads")
        .expect("a summary section");
    let stats = summary.stats.as_ref().expect("statistics");
    assert_eq!(stats.message_count, messages);
    assert!(
        summary.chunk_indexes.len() >= 2,
        "{} chunks",
        summary.chunk_indexes.len()
    );
    // Read by its index, chunk by chunk, the file gives the same messages.
    let indexed: usize = summary
        .chunk_indexes
        .iter()
        .map(|index| {
            let chunk = summary.stream_chunk(&bytes, index).unwrap();
            let read: Result<Vec<_>, _> = chunk.collect();
            read.expect("every message of the chunk reads").len()
        })
        .sum();
    assert_eq!(indexed as u64, messages);
    // Every row the file holds is whole (all its topics) and the rows run from step 0 on.
    let joint = steps.get("/joint_states").cloned().unwrap_or_default();
    let kept = joint.len() as u64;
    assert!(
        kept > 0 && kept <= taken,
        "{kept} rows kept of {taken} taken"
    );
    assert_eq!(joint, (0..kept).collect::<Vec<_>>());
    assert!(
        text.contains(&format!("step {}", kept - 1)),
        "the error names the last row kept, step {}: {text}",
        kept - 1
    );
    eprintln!(
        "log.mcap: {kept} rows of {taken} taken, {} bytes in {} chunks: {text}",
        bytes.len(),
        summary.chunk_indexes.len()
    );
    for topic in ["/task", "/controller"] {
        assert_eq!(steps.get(topic), Some(&joint), "{topic}");
    }
    assert_eq!(per_topic.get("/tf"), Some(&kept));
    assert!(per_topic.get("/scene").is_some_and(|&n| n >= kept));
    // The room reserved for the end of the file is given back.
    assert!(
        allocated(&path) <= (bytes.len() as u64).next_multiple_of(4096) + 4096,
        "{} bytes allocated for a file of {}",
        allocated(&path),
        bytes.len()
    );
}

/// A check this machine cannot make: noted outside CI; with `CI` set a failure unless `tmpfs`
/// is declared in `COSIM_DECLARED_SKIPS` (as launch/tests/common/mod.rs's `skip` does).
fn skip(why: &str) {
    let declared = std::env::var("COSIM_DECLARED_SKIPS").unwrap_or_default();
    if std::env::var_os("CI").is_some() && !declared.split(',').any(|d| d.trim() == "tmpfs") {
        panic!("a check was skipped under CI (tmpfs: {why}); declare it in COSIM_DECLARED_SKIPS");
    }
    eprintln!("skipped (tmpfs): {why}");
}
