//! Records the commit the plant is built from, for `summary.json` (`cosim.revision`): the
//! output of `git rev-parse HEAD`, or "unknown" outside a git checkout. Uncommitted changes
//! in the work tree are not detected.

use std::path::Path;
use std::process::Command;

fn git(args: &[&str]) -> Option<String> {
    let out = Command::new("git")
        .args(args)
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .output()
        .ok()?;
    out.status
        .success()
        .then(|| String::from_utf8_lossy(&out.stdout).trim().to_string())
        .filter(|s| !s.is_empty())
}

fn main() {
    let revision = git(&["rev-parse", "HEAD"]).unwrap_or_else(|| "unknown".into());
    println!("cargo:rustc-env=COSIM_REVISION={revision}");
    println!("cargo:rerun-if-changed=build.rs");
    // A new commit moves HEAD or the branch it names: run again then (only files that exist,
    // so that a missing one does not make every build run this script).
    if let Some(dir) = git(&["rev-parse", "--absolute-git-dir"]) {
        let mut watch = vec![format!("{dir}/HEAD"), format!("{dir}/packed-refs")];
        if let Some(branch) = git(&["symbolic-ref", "-q", "HEAD"]) {
            watch.push(format!("{dir}/{branch}"));
        }
        for f in watch.iter().filter(|f| Path::new(f).exists()) {
            println!("cargo:rerun-if-changed={f}");
        }
    }
}
