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
/// wrong path neither hangs nor fills the memory.
pub fn read_text_file(path: &Path, max_bytes: u64) -> std::io::Result<String> {
    use std::io::Read;
    let md = std::fs::metadata(path)?;
    if !md.is_file() {
        return Err(std::io::Error::new(
            std::io::ErrorKind::InvalidInput,
            "not a regular file (a directory, FIFO or device cannot be read as one)",
        ));
    }
    if md.len() > max_bytes {
        return Err(std::io::Error::new(
            std::io::ErrorKind::InvalidInput,
            format!("{} bytes; at most {max_bytes} are read", md.len()),
        ));
    }
    let mut text = String::new();
    std::fs::File::open(path)?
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
