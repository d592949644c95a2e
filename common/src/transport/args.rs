//! The transport flags every plant and controller process takes, defined once: which
//! transport, and for Zenoh where the peer is. `cosim run` passes them on to the processes it
//! starts.

use std::path::PathBuf;

use super::{LinkOptions, TransportKind, ZenohOptions};
use crate::wait::WaitStrategy;

/// `--transport`, and Zenoh's `--listen`, `--connect` and `--zenoh-config`.
#[derive(Debug, Clone, Default, PartialEq, Eq, clap::Args)]
pub struct TransportArgs {
    /// Transport to the peer process; both sides must use the same: iceoryx2 (shared memory,
    /// one host) or zenoh (network, docs/cross-host.md).
    #[arg(long, value_name = "NAME", default_value_t)]
    pub transport: TransportKind,
    /// Zenoh: an endpoint to listen on, e.g. tcp/127.0.0.1:7447 (repeatable). Without
    /// endpoints or a configuration file, the peer is found by multicast scouting.
    #[arg(long, value_name = "ENDPOINT")]
    pub listen: Vec<String>,
    /// Zenoh: an endpoint to connect to, the peer's or a router's, e.g. tcp/127.0.0.1:7447
    /// (repeatable); retried until it is up.
    #[arg(long, value_name = "ENDPOINT")]
    pub connect: Vec<String>,
    /// Zenoh: a Zenoh configuration file (json5 or yaml); --listen and --connect apply on top.
    #[arg(long, value_name = "FILE")]
    pub zenoh_config: Option<PathBuf>,
}

impl TransportArgs {
    /// The link options of these flags with waiting strategy `wait`. Zenoh flags with another
    /// transport are refused: they would be silently ignored.
    pub fn link_options(&self, wait: WaitStrategy) -> Result<LinkOptions, String> {
        if self.transport != TransportKind::Zenoh && self.has_zenoh_flags() {
            return Err(format!(
                "--listen, --connect and --zenoh-config are for --transport zenoh, not {}",
                self.transport
            ));
        }
        Ok(LinkOptions {
            wait,
            zenoh: ZenohOptions {
                listen: self.listen.clone(),
                connect: self.connect.clone(),
                config: self.zenoh_config.clone(),
            },
        })
    }

    /// Whether any Zenoh flag is given.
    pub fn has_zenoh_flags(&self) -> bool {
        !(self.listen.is_empty() && self.connect.is_empty() && self.zenoh_config.is_none())
    }

    /// The flags as command-line arguments, to pass on to a process.
    pub fn to_args(&self) -> Vec<String> {
        let mut args = vec!["--transport".to_string(), self.transport.as_str().into()];
        for e in &self.listen {
            args.extend(["--listen".into(), e.clone()]);
        }
        for e in &self.connect {
            args.extend(["--connect".into(), e.clone()]);
        }
        if let Some(f) = &self.zenoh_config {
            args.extend(["--zenoh-config".into(), f.display().to_string()]);
        }
        args
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::Parser;

    #[derive(Debug, clap::Parser)]
    struct Cli {
        #[command(flatten)]
        t: TransportArgs,
    }

    #[test]
    fn the_flags_pass_on_as_they_were_given_and_zenoh_flags_need_zenoh() {
        let given = [
            "x",
            "--transport",
            "zenoh",
            "--listen",
            "tcp/127.0.0.1:7447",
            "--connect",
            "tcp/127.0.0.2:7447",
            "--connect",
            "tcp/127.0.0.3:7447",
            "--zenoh-config",
            "z.json5",
        ];
        let t = Cli::parse_from(given).t;
        assert_eq!(t.to_args(), given[1..]);
        let o = t.link_options(WaitStrategy::Block).unwrap();
        assert_eq!(o.zenoh.connect.len(), 2);
        assert_eq!(o.wait, WaitStrategy::Block);
        let t = Cli::parse_from(["x", "--listen", "tcp/127.0.0.1:7447"]).t;
        let e = t.link_options(WaitStrategy::Block).unwrap_err();
        assert!(
            e.contains("--transport zenoh") && e.contains("iceoryx2"),
            "{e}"
        );
        assert_eq!(
            Cli::parse_from(["x"]).t.to_args(),
            ["--transport", "iceoryx2"]
        );
    }
}
