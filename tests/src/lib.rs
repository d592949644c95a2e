//! Shared helpers of the cross-crate tests: seeded random states, paths to shipped files and
//! the shortened paper configuration.

use nalgebra::DVector;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// A reproducible random generator for test `seed`.
pub fn rng(seed: u64) -> ChaCha8Rng {
    ChaCha8Rng::seed_from_u64(seed)
}

/// A vector of `n` uniform samples in `[-scale, scale]`.
pub fn random_vec(rng: &mut ChaCha8Rng, n: usize, scale: f64) -> DVector<f64> {
    DVector::from_fn(n, |_, _| rng.random_range(-scale..=scale))
}

/// Path of a file in the workspace root.
pub fn workspace_file(rel: &str) -> std::path::PathBuf {
    std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("..")
        .join(rel)
}

/// configs/paper.toml with its duration set to `duration` seconds (the edit is checked, so a
/// change of the file's wording fails here rather than leaving the run at 2 s).
pub fn paper_config(duration: f64) -> cosim_common::formats::config::RunConfig {
    let text = std::fs::read_to_string(workspace_file("configs/paper.toml")).unwrap();
    let from = "duration = 2.0      # s, a";
    assert!(
        text.contains(from),
        "configs/paper.toml no longer says {from:?}"
    );
    let text = text.replacen(from, &format!("duration = {duration:?}      # s, a"), 1);
    cosim_common::formats::config::RunConfig::from_toml_str(
        &text,
        std::path::Path::new("paper.toml"),
    )
    .unwrap()
}
