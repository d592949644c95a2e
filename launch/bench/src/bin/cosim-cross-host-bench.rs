//! Round trips between two "hosts": two network namespaces joined by a veth pair, addresses in
//! 127.0.0.0/8 (`route_localnet`), as the cross-host tests make them. Measured in one run, row
//! after row in rounds so that a noisy moment of the shared machine is spread over all rows:
//!
//! - `zenoh`: the product's Zenoh links (`ZenohPlantLink` in namespace A, `ZenohControllerLink`
//!   in B) carrying the lockstep's messages, the controller side answering at once;
//! - `tcp`: a plain TCP ping-pong over the same veth with the same message sizes (568 bytes
//!   out, 440 back; `TCP_NODELAY`, blocking reads): the floor for any network transport;
//! - `iceoryx2`: the product's iceoryx2 links between two processes of one host.
//!
//! Each row is run with the waiting strategies given (`--wait`, default block and hybrid).
//! Prints a Markdown table: median, p99 and max round trip, and each Zenoh row's median and
//! p99 against TCP's. Needs root (namespaces).
//!
//! `cargo run --release -p cosim-bench --bin cosim-cross-host-bench -- --trips 20000`

use std::io::{Read, Write};
use std::net::{TcpListener, TcpStream};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use anyhow::{bail, Context};
use cosim_common::msg::{Header, JointCommand, MsgKind, PlantState};
use cosim_common::physics::model::RobotModel;
use cosim_common::transport::{
    open_controller_link, open_plant_link, ControllerLink, LinkOptions, PlantLink, TransportKind,
    ZenohOptions,
};
use cosim_common::wait::WaitStrategy;

const STATE_BYTES: usize = std::mem::size_of::<PlantState>();
const COMMAND_BYTES: usize = std::mem::size_of::<JointCommand>();
const TIMEOUT: Duration = Duration::from_secs(20);
const PORT_ZENOH: u16 = 7447;
const PORT_TCP: u16 = 7448;

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    match args.first().map(String::as_str) {
        Some("tcp-server") => tcp_server(&args[1]),
        Some("tcp-client") => print_samples(&tcp_client(&args[1], args[2].parse()?)?),
        Some("plant") => {
            let (kind, wait, endpoint, run, trips) = role_args(&args)?;
            let opts = options(kind, wait, |z| z.listen = endpoint.into_iter().collect());
            let mut link = open_plant_link(kind, &run, &opts)?;
            print_samples(&echo_plant(&mut *link, trips)?)
        }
        Some("controller") => {
            let (kind, wait, endpoint, run, _) = role_args(&args)?;
            let opts = options(kind, wait, |z| z.connect = endpoint.into_iter().collect());
            let mut link = open_controller_link(kind, &run, &opts)?;
            echo_controller(&mut *link)
        }
        _ => orchestrate(&args),
    }
}

/// `plant|controller KIND WAIT ENDPOINT|- RUN TRIPS`.
fn role_args(
    args: &[String],
) -> anyhow::Result<(TransportKind, WaitStrategy, Option<String>, String, u64)> {
    let [_, kind, wait, endpoint, run, trips] = args else {
        bail!("usage: plant|controller KIND WAIT ENDPOINT|- RUN TRIPS");
    };
    Ok((
        kind.parse().map_err(anyhow::Error::msg)?,
        wait.parse().map_err(anyhow::Error::msg)?,
        (endpoint != "-").then(|| endpoint.clone()),
        run.clone(),
        trips.parse()?,
    ))
}

fn options(
    kind: TransportKind,
    wait: WaitStrategy,
    f: impl FnOnce(&mut ZenohOptions),
) -> LinkOptions {
    let mut o = LinkOptions {
        wait,
        ..LinkOptions::default()
    };
    if kind == TransportKind::Zenoh {
        f(&mut o.zenoh);
    }
    o
}

fn print_samples(samples: &[f64]) -> anyhow::Result<()> {
    let text: Vec<String> = samples.iter().map(|s| format!("{s}")).collect();
    println!("{}", text.join(" "));
    Ok(())
}

fn hello() -> Header {
    Header::for_run(&RobotModel::paper_3r(), 1_000_000)
}

/// The plant-like side: `trips` round trips state → command, each timed, ns.
fn echo_plant(link: &mut dyn PlantLink, trips: u64) -> anyhow::Result<Vec<f64>> {
    let h = hello();
    link.connect(&PlantState::zeroed(h), Instant::now() + TIMEOUT)?;
    let mut samples = Vec::with_capacity(usize::try_from(trips).unwrap_or(0));
    for k in 0..trips {
        let t0 = Instant::now();
        link.send_state(&PlantState::zeroed(Header::with(&h, MsgKind::Step, k)))?;
        loop {
            let c = link.recv_command(t0 + TIMEOUT)?;
            if c.header.msg_kind() == Some(MsgKind::Step) && c.header.step == k {
                break;
            }
        }
        samples.push(t0.elapsed().as_nanos() as f64);
    }
    link.send_state(&PlantState::zeroed(Header::with(&h, MsgKind::End, trips)))?;
    let deadline = Instant::now() + Duration::from_secs(2);
    while let Ok(c) = link.recv_command(deadline) {
        if c.header.msg_kind() == Some(MsgKind::End) {
            break;
        }
    }
    Ok(samples)
}

/// The controller-like side: answers every state at once.
fn echo_controller(link: &mut dyn ControllerLink) -> anyhow::Result<()> {
    let h = Header {
        controller_token: 1,
        ..hello()
    };
    link.connect(&JointCommand::zeroed(h), Instant::now() + TIMEOUT)?;
    loop {
        let s = link.recv_state(Instant::now() + TIMEOUT)?;
        let kind = s.header.msg_kind();
        if matches!(kind, Some(MsgKind::Step) | Some(MsgKind::End)) {
            let k = kind.unwrap_or(MsgKind::Step);
            link.send_command(&JointCommand::zeroed(Header::with(&h, k, s.header.step)))?;
            if k == MsgKind::End {
                return Ok(());
            }
        }
    }
}

/// Answers each 568-byte request with 440 bytes, until the client closes.
fn tcp_server(addr: &str) -> anyhow::Result<()> {
    let listener = TcpListener::bind(addr).with_context(|| format!("listen on {addr}"))?;
    let (mut s, _) = listener.accept()?;
    s.set_nodelay(true)?;
    let (mut req, resp) = ([0u8; COMMAND_BYTES], [0u8; STATE_BYTES]);
    while s.read_exact(&mut req).is_ok() {
        s.write_all(&resp)?;
    }
    Ok(())
}

fn tcp_client(addr: &str, trips: u64) -> anyhow::Result<Vec<f64>> {
    let t0 = Instant::now();
    let mut s = loop {
        match TcpStream::connect(addr) {
            Ok(s) => break s,
            Err(_) if t0.elapsed() < TIMEOUT => std::thread::sleep(Duration::from_millis(20)),
            Err(e) => return Err(e).context(format!("connect to {addr}")),
        }
    };
    s.set_nodelay(true)?;
    let (req, mut resp) = ([0u8; COMMAND_BYTES], [0u8; STATE_BYTES]);
    let mut samples = Vec::with_capacity(usize::try_from(trips).unwrap_or(0));
    for _ in 0..trips {
        let t = Instant::now();
        s.write_all(&req)?;
        s.read_exact(&mut resp)?;
        samples.push(t.elapsed().as_nanos() as f64);
    }
    Ok(samples)
}

struct Namespaces {
    a: String,
    b: String,
}

impl Namespaces {
    fn new() -> anyhow::Result<Self> {
        let n = std::process::id() % 200 + 20;
        let ns = Self {
            a: format!("czb{n}a"),
            b: format!("czb{n}b"),
        };
        let (va, vb) = (format!("czb{n}x"), format!("czb{n}y"));
        let ip = |args: &[&str]| -> anyhow::Result<()> {
            let o = Command::new("ip")
                .args(args)
                .output()
                .context("ip (iproute2)")?;
            if !o.status.success() {
                bail!(
                    "ip {}: {}",
                    args.join(" "),
                    String::from_utf8_lossy(&o.stderr).trim()
                );
            }
            Ok(())
        };
        ip(&["netns", "add", &ns.a])?;
        ip(&["netns", "add", &ns.b])?;
        ip(&["link", "add", &va, "type", "veth", "peer", "name", &vb])?;
        ip(&["link", "set", &va, "netns", &ns.a])?;
        ip(&["link", "set", &vb, "netns", &ns.b])?;
        for (name, dev, addr) in [(&ns.a, &va, "127.78.0.1/24"), (&ns.b, &vb, "127.78.0.2/24")] {
            for key in [
                "net.ipv4.conf.all.route_localnet=1".to_string(),
                format!("net.ipv4.conf.{dev}.route_localnet=1"),
            ] {
                ip(&["netns", "exec", name, "sysctl", "-qw", &key])?;
            }
            ip(&["-n", name, "addr", "add", addr, "dev", dev])?;
            ip(&["-n", name, "link", "set", dev, "up"])?;
        }
        Ok(ns)
    }
}

impl Drop for Namespaces {
    fn drop(&mut self) {
        for ns in [&self.a, &self.b] {
            let _ = Command::new("ip").args(["netns", "del", ns]).output();
        }
    }
}

/// Runs `server` (in `server_ns`, or on this host) and `client` (likewise), returns the
/// client's samples.
fn pair(
    server_ns: Option<&str>,
    server: &[String],
    client_ns: Option<&str>,
    client: &[String],
) -> anyhow::Result<Vec<f64>> {
    let exe = std::env::current_exe()?;
    let cmd = |ns: Option<&str>, args: &[String]| {
        let mut c = match ns {
            Some(ns) => {
                let mut c = Command::new("ip");
                c.args(["netns", "exec", ns]).arg(&exe);
                c
            }
            None => Command::new(&exe),
        };
        c.args(args).stdout(Stdio::piped()).stderr(Stdio::inherit());
        c
    };
    let mut s = cmd(server_ns, server).spawn()?;
    let out = cmd(client_ns, client).output()?;
    let _ = s.wait();
    if !out.status.success() {
        bail!("{} failed", client.join(" "));
    }
    String::from_utf8(out.stdout)?
        .split_whitespace()
        .map(|x| x.parse::<f64>().map_err(anyhow::Error::from))
        .collect()
}

fn quantile(sorted: &[f64], q: f64) -> f64 {
    sorted[((sorted.len() as f64 - 1.0) * q).round() as usize]
}

fn orchestrate(args: &[String]) -> anyhow::Result<()> {
    let mut trips: u64 = 20_000;
    let mut rounds: usize = 3;
    let mut waits = vec![WaitStrategy::Block, WaitStrategy::Hybrid];
    let mut it = args.iter();
    while let Some(a) = it.next() {
        let mut value = || it.next().context(format!("{a} needs a value"));
        match a.as_str() {
            "--trips" => trips = value()?.parse()?,
            "--rounds" => rounds = value()?.parse()?,
            "--wait" => {
                waits = value()?
                    .split(',')
                    .map(|w| w.parse().map_err(anyhow::Error::msg))
                    .collect::<anyhow::Result<_>>()?
            }
            other => bail!("unknown argument {other:?} (--trips N, --rounds N, --wait LIST)"),
        }
    }
    let ns = Namespaces::new().context("two network namespaces (root needed)")?;
    let per_round = (trips / rounds as u64).max(1);
    let s = |x: &str| x.to_string();
    let mut rows: Vec<(String, Vec<f64>)> = Vec::new();
    let zenoh_ep = format!("tcp/127.78.0.1:{PORT_ZENOH}");
    let tcp_addr = format!("127.78.0.2:{PORT_TCP}");
    for round in 0..rounds {
        let mut measured: Vec<(String, Vec<f64>)> = Vec::new();
        measured.push((
            "tcp ping-pong, two namespaces".into(),
            pair(
                Some(&ns.b),
                &[s("tcp-server"), tcp_addr.clone()],
                Some(&ns.a),
                &[s("tcp-client"), tcp_addr.clone(), per_round.to_string()],
            )?,
        ));
        for w in &waits {
            let run = format!("xhb-{}-{round}-{w}", std::process::id());
            measured.push((
                format!("zenoh, two namespaces, wait {w}"),
                pair(
                    Some(&ns.b),
                    &[
                        s("controller"),
                        s("zenoh"),
                        w.to_string(),
                        zenoh_ep.clone(),
                        run.clone(),
                        s("0"),
                    ],
                    Some(&ns.a),
                    &[
                        s("plant"),
                        s("zenoh"),
                        w.to_string(),
                        zenoh_ep.clone(),
                        run,
                        per_round.to_string(),
                    ],
                )?,
            ));
            let run = format!("xhb-{}-{round}-{w}-i", std::process::id());
            measured.push((
                format!("iceoryx2, one host, wait {w}"),
                pair(
                    None,
                    &[
                        s("controller"),
                        s("iceoryx2"),
                        w.to_string(),
                        s("-"),
                        run.clone(),
                        s("0"),
                    ],
                    None,
                    &[
                        s("plant"),
                        s("iceoryx2"),
                        w.to_string(),
                        s("-"),
                        run,
                        per_round.to_string(),
                    ],
                )?,
            ));
        }
        for (name, samples) in measured {
            match rows.iter_mut().find(|(n, _)| *n == name) {
                Some((_, all)) => all.extend(samples),
                None => rows.push((name, samples)),
            }
        }
    }
    let stats: Vec<(String, f64, f64, f64, usize)> = rows
        .into_iter()
        .map(|(name, mut v)| {
            v.sort_by(f64::total_cmp);
            let n = v.len();
            (name, quantile(&v, 0.5), quantile(&v, 0.99), v[n - 1], n)
        })
        .collect();
    let tcp = stats[0].clone();
    println!("| round trip | median, µs | p99, µs | max, µs | trips | median / TCP | p99 / TCP |");
    println!("|---|---:|---:|---:|---:|---:|---:|");
    for (name, med, p99, max, n) in &stats {
        println!(
            "| {name} | {:.1} | {:.1} | {:.0} | {n} | {:.2} | {:.2} |",
            med / 1e3,
            p99 / 1e3,
            max / 1e3,
            med / tcp.1,
            p99 / tcp.2
        );
    }
    Ok(())
}
