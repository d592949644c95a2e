//! What cosim reads from files: the TOML run configuration ([`config`]), the sweep file of
//! `cosim sweep` ([`sweep`]) and robot descriptions in URDF ([`urdf`]); and what it writes
//! for other programs: the model of a run as JSON ([`model_json`]) and as URDF for viewers
//! ([`urdf_write`]). The readers turn text into the plain types of [`crate::physics`] and
//! name the file, line and element of what they refuse.

pub mod config;
pub mod model_json;
pub mod sweep;
pub mod urdf;
pub mod urdf_write;

use std::path::Path;

/// Reads a text file that must be a regular file of at most `max_bytes` bytes: a FIFO, a
/// device (e.g. `/dev/zero`) or a directory is refused before anything is read, so that a
/// wrong path neither hangs nor fills the memory. A symbolic link is followed (the user named
/// this file); see [`read_back_text`] for files cosim reads back from its own outputs.
pub fn read_text_file(path: &Path, max_bytes: u64) -> std::io::Result<String> {
    read_regular(path, max_bytes, Links::Follow)
}

/// Reads back a file cosim wrote itself (a run's `summary.json`, `log.csv`, a sweep's
/// markers), which another process may have replaced: a symbolic link, a FIFO, a device or
/// a directory is refused without being opened for reading or waited on, and at most
/// `max_bytes` bytes are read.
pub fn read_back_text(path: &Path, max_bytes: u64) -> std::io::Result<String> {
    read_regular(path, max_bytes, Links::Refuse)
}

/// Opens a file cosim reads back from its own outputs for reading, as [`read_back_text`]
/// does (no link followed, a regular file of at most `max_bytes` bytes, no wait on a FIFO),
/// for readers that stream it. Reads from the handle past `max_bytes` are the caller's to
/// bound (e.g. with `Read::take`), since the file may still grow.
pub fn open_read_back(path: &Path, max_bytes: u64) -> std::io::Result<std::fs::File> {
    open_regular(path, max_bytes, Links::Refuse)
}

#[derive(Clone, Copy)]
enum Links {
    Follow,
    Refuse,
}

fn open_regular(path: &Path, max_bytes: u64, links: Links) -> std::io::Result<std::fs::File> {
    use nix::fcntl::OFlag;
    use std::os::unix::fs::OpenOptionsExt;
    let invalid = |what: String| std::io::Error::new(std::io::ErrorKind::InvalidInput, what);
    // O_NONBLOCK: opening a FIFO for reading returns at once instead of waiting for a
    // writer; the type is checked on the open handle below, so nothing can be swapped in
    // between the check and the read.
    let mut flags = OFlag::O_NONBLOCK;
    if let Links::Refuse = links {
        flags |= OFlag::O_NOFOLLOW;
    }
    let file = std::fs::OpenOptions::new()
        .read(true)
        .custom_flags(flags.bits())
        .open(path)
        .map_err(|e| {
            if e.raw_os_error() == Some(nix::libc::ELOOP) {
                invalid("a symbolic link, which cosim does not follow in its own outputs".into())
            } else {
                e
            }
        })?;
    let md = file.metadata()?;
    if !md.is_file() {
        return Err(invalid(
            "not a regular file (a directory, FIFO or device cannot be read as one)".into(),
        ));
    }
    if md.len() > max_bytes {
        return Err(invalid(format!(
            "{} bytes; at most {max_bytes} are read",
            md.len()
        )));
    }
    // Back to blocking reads: a regular file never waits, and the flag is no part of it.
    nix::fcntl::fcntl(&file, nix::fcntl::FcntlArg::F_SETFL(OFlag::empty()))
        .map_err(std::io::Error::from)?;
    Ok(file)
}

fn read_regular(path: &Path, max_bytes: u64, links: Links) -> std::io::Result<String> {
    use std::io::Read;
    let mut text = String::new();
    open_regular(path, max_bytes, links)?
        .take(max_bytes + 1)
        .read_to_string(&mut text)?;
    if text.len() as u64 > max_bytes {
        return Err(std::io::Error::new(
            std::io::ErrorKind::InvalidInput,
            format!("grew past {max_bytes} bytes while being read"),
        ));
    }
    Ok(text)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn scratch(name: &str) -> std::path::PathBuf {
        let d = std::env::temp_dir().join(format!("cosim-readback-{}-{name}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        std::fs::create_dir_all(&d).unwrap();
        d
    }

    #[test]
    fn a_file_read_back_is_refused_when_it_is_a_link_even_to_a_readable_file() {
        let d = scratch("link");
        std::fs::write(d.join("target.json"), "{}").unwrap();
        std::os::unix::fs::symlink(d.join("target.json"), d.join("summary.json")).unwrap();
        let e = read_back_text(&d.join("summary.json"), 1000).unwrap_err();
        assert!(e.to_string().contains("symbolic link"), "{e}");
        // The configuration reader follows it: the user named that path.
        assert_eq!(read_text_file(&d.join("summary.json"), 1000).unwrap(), "{}");
    }

    #[test]
    fn a_fifo_is_refused_at_once_instead_of_waiting_for_a_writer() {
        let d = scratch("fifo");
        let fifo = d.join("summary.json");
        nix::unistd::mkfifo(&fifo, nix::sys::stat::Mode::from_bits_truncate(0o600)).unwrap();
        // Without O_NONBLOCK this open would wait for a writer for ever.
        let e = read_back_text(&fifo, 1000).unwrap_err();
        assert!(e.to_string().contains("not a regular file"), "{e}");
        let e = read_text_file(&fifo, 1000).unwrap_err();
        assert!(e.to_string().contains("not a regular file"), "{e}");
    }

    #[test]
    fn a_device_is_refused_before_anything_is_read() {
        for dev in ["/dev/zero", "/dev/full"] {
            let e = read_text_file(Path::new(dev), 1 << 20).unwrap_err();
            assert!(e.to_string().contains("not a regular file"), "{dev}: {e}");
        }
    }

    #[test]
    fn a_file_over_the_bound_is_refused_by_size() {
        let d = scratch("big");
        std::fs::write(d.join("log.csv"), vec![b'x'; 2000]).unwrap();
        let e = read_back_text(&d.join("log.csv"), 1000).unwrap_err();
        assert!(e.to_string().contains("2000 bytes"), "{e}");
        assert_eq!(
            read_back_text(&d.join("log.csv"), 2000).unwrap().len(),
            2000
        );
    }
}
