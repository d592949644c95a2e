//! `cosim bench`: whole-run benchmarks (being written).

/// Arguments of `cosim bench`.
#[derive(Debug, Clone, clap::Args)]
pub struct BenchArgs {}

/// Runs the benchmarks.
pub fn main_with(_args: &BenchArgs) -> anyhow::Result<()> {
    anyhow::bail!("cosim bench is not implemented yet")
}
