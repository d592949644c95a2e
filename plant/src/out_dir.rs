//! The output directory of a run: created and checked before any link opens, held by a lock
//! for as long as the run writes to it, and never written through an existing file or symlink.
//!
//! A directory that already holds a run's outputs is refused unless the user asks to replace
//! them (`--force`); then the earlier files are removed, not overwritten, so a symlink planted
//! at an output path is removed rather than followed. Two live runs on one directory are
//! refused through an advisory lock on [`LOCK_FILE`] (`flock`, released by the kernel when the
//! process ends, however it ends; taken with `nix`).

use std::fs::{File, OpenOptions};
use std::io;
use std::os::unix::fs::OpenOptionsExt;
use std::path::{Path, PathBuf};

use nix::fcntl::{Flock, FlockArg, OFlag};

/// Files a run writes into its output directory.
pub const RUN_FILES: [&str; 9] = [
    "log.csv",
    "log.mcap",
    "summary.json",
    "model.json",
    "events.log",
    "timing.csv",
    "figure.png",
    "latency.png",
    "arm.gif",
];

/// The lock file of an output directory.
pub const LOCK_FILE: &str = ".cosim.lock";

/// An output directory claimed by this process; the claim ends when it is dropped.
#[derive(Debug)]
pub struct OutDirClaim {
    _lock: Flock<File>,
    dir: PathBuf,
}

impl OutDirClaim {
    /// The claimed directory.
    pub fn dir(&self) -> &Path {
        &self.dir
    }
}

fn err(kind: io::ErrorKind, msg: String) -> io::Error {
    io::Error::new(kind, msg)
}

/// Creates `dir` if needed and checks that it is a directory this process can write.
fn ensure_dir(dir: &Path) -> io::Result<()> {
    std::fs::create_dir_all(dir).map_err(|e| {
        err(
            e.kind(),
            format!("cannot create the output directory {}: {e}", dir.display()),
        )
    })?;
    let md = std::fs::metadata(dir)?;
    if !md.is_dir() {
        return Err(err(
            io::ErrorKind::NotADirectory,
            format!("the output path {} is not a directory", dir.display()),
        ));
    }
    Ok(())
}

/// Opens (creating) the lock file of `dir` without following a symlink, and tries the lock.
fn try_lock(dir: &Path) -> io::Result<Flock<File>> {
    let path = dir.join(LOCK_FILE);
    let file = OpenOptions::new()
        .read(true)
        .write(true)
        .create(true)
        .truncate(false)
        .custom_flags(OFlag::O_NOFOLLOW.bits())
        .open(&path)
        .map_err(|e| {
            err(
                e.kind(),
                format!(
                    "cannot open the lock file {} (a symlink there is refused): {e}",
                    path.display()
                ),
            )
        })?;
    Flock::lock(file, FlockArg::LockExclusiveNonblock).map_err(|(_, errno)| {
        if errno == nix::errno::Errno::EWOULDBLOCK {
            err(
                io::ErrorKind::WouldBlock,
                format!(
                    "another run is writing to {} right now; wait for it to end, or give this \
                     run another --out",
                    dir.display()
                ),
            )
        } else {
            err(
                io::ErrorKind::Other,
                format!("cannot lock {}: {errno}", path.display()),
            )
        }
    })
}

/// The earlier outputs (files or symlinks of a run's file names) present in `dir`.
fn earlier_outputs(dir: &Path, names: &[&str]) -> Vec<PathBuf> {
    names
        .iter()
        .map(|n| dir.join(n))
        .filter(|p| std::fs::symlink_metadata(p).is_ok())
        .collect()
}

fn refuse_earlier(dir: &Path, found: &[PathBuf]) -> io::Error {
    let run = std::fs::read_to_string(dir.join("summary.json"))
        .ok()
        .and_then(|t| serde_json::from_str::<serde_json::Value>(&t).ok())
        .and_then(|v| v.get("run").and_then(|r| r.as_str()).map(str::to_owned));
    let names: Vec<String> = found
        .iter()
        .filter_map(|p| p.file_name().map(|n| n.to_string_lossy().into_owned()))
        .collect();
    err(
        io::ErrorKind::AlreadyExists,
        format!(
            "{} already holds the outputs of {} ({}); pass --force to replace them, or give \
             this run another --out",
            dir.display(),
            run.map_or("an earlier run".into(), |r| format!("run {r}")),
            names.join(", ")
        ),
    )
}

/// Checks, without claiming it, that `dir` can take the outputs of a new run: creates it,
/// refuses earlier outputs among `names` unless `replace`, and refuses a directory another
/// run holds. Used by launchers before they start any process.
pub fn check(dir: &Path, names: &[&str], replace: bool) -> io::Result<()> {
    ensure_dir(dir)?;
    drop(try_lock(dir)?);
    let found = earlier_outputs(dir, names);
    if !found.is_empty() && !replace {
        return Err(refuse_earlier(dir, &found));
    }
    Ok(())
}

/// Claims `dir` for a run writing `names`: creates it, takes its lock, and refuses earlier
/// outputs unless `replace`, in which case they are removed (so that every output is created
/// anew, see [`create_file`]).
pub fn claim(dir: &Path, names: &[&str], replace: bool) -> io::Result<OutDirClaim> {
    ensure_dir(dir)?;
    let lock = try_lock(dir)?;
    let found = earlier_outputs(dir, names);
    if !found.is_empty() {
        if !replace {
            return Err(refuse_earlier(dir, &found));
        }
        for p in &found {
            std::fs::remove_file(p).map_err(|e| {
                err(
                    e.kind(),
                    format!("cannot remove the earlier output {}: {e}", p.display()),
                )
            })?;
        }
    }
    Ok(OutDirClaim {
        _lock: lock,
        dir: dir.to_owned(),
    })
}

/// Creates an output file that must not exist yet: an existing file or symlink at `path`
/// (e.g. planted after the directory was claimed) is an error, never written through.
pub fn create_file(path: &Path) -> io::Result<File> {
    OpenOptions::new()
        .write(true)
        .create_new(true)
        .open(path)
        .map_err(|e| {
            let why = if e.kind() == io::ErrorKind::AlreadyExists {
                "it already exists (outputs are never written through an existing file or \
                 symlink)"
                    .to_string()
            } else {
                e.to_string()
            };
            err(e.kind(), format!("cannot create {}: {why}", path.display()))
        })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn scratch(name: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("cosim-outdir-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        d
    }

    #[test]
    fn a_directory_with_earlier_outputs_is_refused_unless_replaced() {
        let d = scratch("earlier");
        let c = claim(&d, &RUN_FILES, false).unwrap();
        create_file(&d.join("log.csv")).unwrap();
        drop(c);
        let e = claim(&d, &RUN_FILES, false).unwrap_err();
        assert!(e.to_string().contains("--force"), "{e}");
        assert!(e.to_string().contains("log.csv"), "{e}");
        assert!(check(&d, &RUN_FILES, false).is_err());
        let c = claim(&d, &RUN_FILES, true).unwrap();
        assert!(
            !d.join("log.csv").exists(),
            "replaced outputs are removed first"
        );
        drop(c);
        std::fs::remove_dir_all(&d).unwrap();
    }

    #[test]
    fn a_symlink_at_an_output_path_is_removed_not_followed() {
        let d = scratch("symlink");
        std::fs::create_dir_all(&d).unwrap();
        let target = d.join("precious.txt");
        std::fs::write(&target, "keep me").unwrap();
        std::os::unix::fs::symlink(&target, d.join("summary.json")).unwrap();
        // Without --force the symlink counts as an earlier output.
        assert!(claim(&d, &RUN_FILES, false).is_err());
        let c = claim(&d, &RUN_FILES, true).unwrap();
        std::os::unix::fs::symlink(&target, d.join("log.csv")).unwrap();
        // Planted after the claim: creating the file fails instead of writing the target.
        let e = create_file(&d.join("log.csv")).unwrap_err();
        assert!(e.to_string().contains("never written through"), "{e}");
        drop(c);
        assert_eq!(std::fs::read_to_string(&target).unwrap(), "keep me");
        std::fs::remove_dir_all(&d).unwrap();
    }

    #[test]
    fn a_directory_claimed_by_a_live_run_is_refused() {
        let d = scratch("locked");
        let c = claim(&d, &RUN_FILES, false).unwrap();
        // flock locks belong to the open file description: a second open in this process
        // conflicts like another process would.
        let e = claim(&d, &RUN_FILES, true).unwrap_err();
        assert!(e.to_string().contains("another run is writing"), "{e}");
        assert!(check(&d, &RUN_FILES, true).is_err());
        drop(c);
        assert!(claim(&d, &RUN_FILES, true).is_ok());
        std::fs::remove_dir_all(&d).unwrap();
    }

    #[test]
    fn an_output_path_that_is_a_file_is_refused() {
        let d = scratch("file");
        std::fs::write(&d, "x").unwrap();
        let e = claim(&d, &RUN_FILES, true).unwrap_err();
        assert!(e.to_string().contains(&d.display().to_string()), "{e}");
        std::fs::remove_file(&d).unwrap();
    }
}
