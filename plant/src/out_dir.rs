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

/// Creates (where missing) the directory `name` inside `parent`, a directory cosim makes in
/// an output tree of its own (a sweep's `runs/` and `runs/NAME/`, a scenario of `cosim paper`,
/// a run of `cosim check`), and returns its path. Whatever stands there already must be a
/// directory itself: a symbolic link (even to a directory), a file or a FIFO is refused, so
/// that no run is ever written outside the tree through a link planted inside it. `name` is
/// one path component.
pub fn subdir(parent: &Path, name: &str) -> io::Result<PathBuf> {
    if name.is_empty() || name == "." || name == ".." || name.contains('/') {
        return Err(err(
            io::ErrorKind::InvalidInput,
            format!(
                "{name:?} is not a directory name inside {}",
                parent.display()
            ),
        ));
    }
    let dir = parent.join(name);
    match std::fs::create_dir(&dir) {
        Ok(()) => return Ok(dir),
        Err(e) if e.kind() == io::ErrorKind::AlreadyExists => {}
        Err(e) => {
            return Err(err(
                e.kind(),
                format!("cannot create the output directory {}: {e}", dir.display()),
            ))
        }
    }
    let md = std::fs::symlink_metadata(&dir)?;
    if md.file_type().is_symlink() {
        return Err(err(
            io::ErrorKind::InvalidInput,
            format!(
                "{} is a symbolic link: cosim writes no outputs through a link inside its                  output tree; remove it (rm {}) and run again",
                dir.display(),
                dir.display()
            ),
        ));
    }
    if !md.is_dir() {
        return Err(err(
            io::ErrorKind::NotADirectory,
            format!(
                "{} is not a directory; remove it and run again",
                dir.display()
            ),
        ));
    }
    Ok(dir)
}

/// Replaces the output file `path` with `bytes`: an earlier file, or a symlink planted there,
/// is removed (never followed), and the file is created anew ([`create_file`]).
pub fn replace_file(path: &Path, bytes: &[u8]) -> io::Result<()> {
    use std::io::Write;
    match std::fs::remove_file(path) {
        Ok(()) => {}
        Err(e) if e.kind() == io::ErrorKind::NotFound => {}
        Err(e) => {
            return Err(err(
                e.kind(),
                format!("cannot remove the earlier {}: {e}", path.display()),
            ))
        }
    }
    create_file(path)?
        .write_all(bytes)
        .map_err(|e| err(e.kind(), format!("cannot write {}: {e}", path.display())))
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
    // Read back bounded, never through a link, a FIFO or a device planted there.
    let run = cosim_common::formats::read_back_text(&dir.join("summary.json"), 16 << 20)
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

    #[test]
    fn a_subdirectory_planted_as_a_link_or_a_file_is_refused_and_nothing_written_through_it() {
        let d = scratch("subdir");
        std::fs::create_dir_all(&d).unwrap();
        let victim = d.join("victim");
        std::fs::create_dir(&victim).unwrap();
        std::os::unix::fs::symlink(&victim, d.join("run1")).unwrap();
        let e = subdir(&d, "run1").unwrap_err();
        assert!(e.to_string().contains("symbolic link"), "{e}");
        std::fs::write(d.join("run2"), b"").unwrap();
        assert!(subdir(&d, "run2").is_err());
        for bad in ["", ".", "..", "a/b"] {
            assert!(subdir(&d, bad).is_err(), "{bad:?}");
        }
        // A real directory is taken as it is, made once and found again.
        assert_eq!(subdir(&d, "run3").unwrap(), d.join("run3"));
        assert_eq!(subdir(&d, "run3").unwrap(), d.join("run3"));
        assert!(std::fs::read_dir(&victim).unwrap().next().is_none());
        std::fs::remove_dir_all(&d).unwrap();
    }

    #[test]
    fn a_replaced_file_removes_a_planted_link_instead_of_writing_its_target() {
        let d = scratch("replace");
        std::fs::create_dir_all(&d).unwrap();
        let target = d.join("precious.txt");
        std::fs::write(&target, "keep me").unwrap();
        std::os::unix::fs::symlink(&target, d.join("config.toml")).unwrap();
        replace_file(&d.join("config.toml"), b"new").unwrap();
        assert_eq!(std::fs::read_to_string(&target).unwrap(), "keep me");
        assert_eq!(
            std::fs::read_to_string(d.join("config.toml")).unwrap(),
            "new"
        );
        std::fs::remove_dir_all(&d).unwrap();
    }

    #[test]
    fn an_earlier_summary_that_is_a_device_is_not_read_when_refusing_a_directory() {
        let d = scratch("devsummary");
        std::fs::create_dir_all(&d).unwrap();
        std::os::unix::fs::symlink("/dev/zero", d.join("summary.json")).unwrap();
        // Reading /dev/zero to its end would never return: the refusal comes at once.
        let e = claim(&d, &RUN_FILES, false).unwrap_err();
        assert!(e.to_string().contains("an earlier run"), "{e}");
        std::fs::remove_dir_all(&d).unwrap();
    }
}
