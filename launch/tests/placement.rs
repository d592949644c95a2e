//! Where `cosim run` puts the plant and the controller and how they wait: chosen from the
//! CPUs the launcher may use and those other runs hold, recorded in `summary.json`, given on
//! the command line, and really applied to the two processes.

mod common;

use std::path::Path;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use common::*;
use cosim_common::placement::{allowed_cpus, try_claim_in, CLAIM_DIR_ENV};

/// `cosim run` of the paper configuration with its CPU claims in `claims`.
fn run_with_claims(claims: &Path, out: &Path, run: &str, extra: &[&str]) -> std::process::Output {
    Command::new(COSIM)
        .args(["run", "--config", paper_toml().to_str().unwrap()])
        .args(["--out", out.to_str().unwrap(), "--run-id", run])
        .args(extra)
        .env(CLAIM_DIR_ENV, claims)
        .stdin(Stdio::null())
        .output()
        .expect("cosim runs")
}

fn placement(out: &Path) -> serde_json::Value {
    summary(out)["placement"].clone()
}

#[test]
fn a_run_with_free_cpus_gets_them_and_says_so_in_the_summary() {
    let (dir, id) = scratch("place-free");
    let claims = dir.join("claims");
    let out = dir.join("out");
    let o = run_with_claims(&claims, &out, &id, &[]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let p = placement(&out);
    assert_eq!(p["chosen_by"], "launcher", "{p}");
    let allowed = allowed_cpus();
    let (pc, cc) = (p["plant_cpu"].as_u64(), p["controller_cpu"].as_u64());
    if allowed.len() >= 2 {
        // Nobody else claims in this directory: two CPUs of its own, polling.
        assert_eq!(p["wait"], "hybrid", "{p}");
        assert!(pc.is_some() && cc.is_some() && pc != cc, "{p}");
    } else {
        assert_eq!(p["wait"], "block", "{p}");
        assert_eq!(pc, cc, "{p}");
    }
    for c in [pc, cc].into_iter().flatten() {
        assert!(
            allowed.contains(&(c as usize)),
            "CPU {c} not in {allowed:?}"
        );
    }
    // The claims end with the run: the CPUs are free again.
    for c in &allowed {
        assert!(
            try_claim_in(&claims, *c).unwrap().is_some(),
            "CPU {c} still held"
        );
    }
}

#[test]
fn when_other_runs_hold_every_cpu_the_pair_shares_one_and_blocks() {
    let (dir, id) = scratch("place-held");
    let claims = dir.join("claims");
    let held: Vec<_> = allowed_cpus()
        .into_iter()
        .map(|c| {
            try_claim_in(&claims, c)
                .unwrap()
                .expect("a fresh claim directory")
        })
        .collect();
    let out = dir.join("out");
    let o = run_with_claims(&claims, &out, &id, &[]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let p = placement(&out);
    assert_eq!(p["wait"], "block", "{p}");
    assert_eq!(p["plant_cpu"], p["controller_cpu"], "{p}");
    assert!(
        p["reason"]
            .as_str()
            .unwrap()
            .contains("other runs hold them"),
        "{p}"
    );
    drop(held);
}

#[test]
fn a_given_wait_and_given_cpus_are_kept() {
    let (dir, id) = scratch("place-given");
    let claims = dir.join("claims");
    let cpu = allowed_cpus()[0].to_string();
    let out = dir.join("out");
    let o = run_with_claims(&claims, &out, &id, &["--cpus", &cpu, "--wait", "spin"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let p = placement(&out);
    assert_eq!(p["chosen_by"], "command line", "{p}");
    assert_eq!(p["wait"], "spin", "{p}");
    assert_eq!(p["plant_cpu"].to_string(), cpu, "{p}");
    assert_eq!(p["controller_cpu"].to_string(), cpu, "{p}");

    let out = dir.join("out-none");
    let o = run_with_claims(&claims, &out, &format!("{id}-n"), &["--cpus", "none"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let p = placement(&out);
    assert!(
        p["plant_cpu"].is_null() && p["controller_cpu"].is_null(),
        "{p}"
    );
    assert_eq!(p["wait"], "hybrid", "{p}");
}

#[test]
fn cpus_the_launcher_may_not_use_are_refused_by_number_before_anything_starts() {
    let (dir, id) = scratch("place-bad");
    let claims = dir.join("claims");
    let out = dir.join("out");
    let o = run_with_claims(&claims, &out, &id, &["--cpus", "0,4095"]);
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("CPU 4095 is not one this process may use"),
        "{err}"
    );
    assert!(!out.join("summary.json").exists());
    let o = run_with_claims(&claims, &out, &id, &["--cpus", "0,1,2"]);
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("names 3 CPUs"), "{err}");
}

/// Process ids whose parent is `ppid`.
fn children_of(ppid: u32) -> Vec<u32> {
    let mut pids = Vec::new();
    for e in std::fs::read_dir("/proc").unwrap().flatten() {
        let Ok(pid) = e.file_name().to_string_lossy().parse::<u32>() else {
            continue;
        };
        let Ok(stat) = std::fs::read_to_string(format!("/proc/{pid}/stat")) else {
            continue;
        };
        // pid (comm) state ppid …: comm may hold spaces, so split after the last ')'.
        let ppid_field = stat
            .rsplit_once(')')
            .and_then(|(_, rest)| rest.split_whitespace().nth(1))
            .and_then(|p| p.parse::<u32>().ok());
        if ppid_field == Some(ppid) {
            pids.push(pid);
        }
    }
    pids
}

fn cpus_allowed_list(pid: u32) -> Option<String> {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).ok()?;
    status
        .lines()
        .find_map(|l| l.strip_prefix("Cpus_allowed_list:"))
        .map(|s| s.trim().to_string())
}

#[test]
fn both_processes_really_run_on_the_cpu_they_were_given() {
    let (dir, id) = scratch("place-pinned");
    let cpu = *allowed_cpus().last().unwrap();
    // 60 s of simulated time: long enough to look at the two processes while they run.
    let config = config_with(
        &dir,
        &[(
            "duration = 2.0      # s, a whole number of periods",
            "duration = 60.0",
        )],
    );
    let out = dir.join("out");
    let mut child = Command::new(COSIM)
        .args(["run", "--config", config.to_str().unwrap()])
        .args(["--out", out.to_str().unwrap(), "--run-id", &id])
        .args(["--cpus", &cpu.to_string()])
        .env(CLAIM_DIR_ENV, dir.join("claims"))
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let start = Instant::now();
    let mut seen: Option<Vec<String>> = None;
    while start.elapsed() < Duration::from_secs(30) && child.try_wait().unwrap().is_none() {
        let kids = children_of(child.id());
        if kids.len() == 2 {
            let lists: Vec<_> = kids.iter().filter_map(|&p| cpus_allowed_list(p)).collect();
            if lists.len() == 2 {
                // The launcher pins each child right after it starts: a first look may come
                // before that, so look until both are pinned (or the time is up).
                let pinned = lists.iter().all(|l| *l == cpu.to_string());
                seen = Some(lists);
                if pinned {
                    break;
                }
            }
        }
        std::thread::sleep(Duration::from_millis(5));
    }
    let (o, _) = wait_bounded(child, Duration::from_secs(120));
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let seen = seen.expect("the plant and the controller were seen running");
    assert_eq!(seen, vec![cpu.to_string(), cpu.to_string()]);
}

#[test]
fn a_plant_refuses_a_placement_that_is_not_one() {
    let (dir, id) = scratch("place-json");
    let o = cosim(&[
        "plant",
        "--run",
        &id,
        "--config",
        paper_toml().to_str().unwrap(),
        "--out",
        dir.join("out").to_str().unwrap(),
        "--placement",
        "{\"wait\": \"nap\"}",
    ]);
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("--placement: not a placement"), "{err}");
}

#[test]
fn a_cpu_other_runs_share_is_not_free_when_its_owner_has_left() {
    use cosim_common::placement::share_least_used_in;
    let (dir, id) = scratch("place-shared");
    let claims = dir.join("claims");
    let allowed = allowed_cpus();
    // Every CPU but the first is owned; the first has no owner but one run sharing it.
    let _owned: Vec<_> = allowed[1..]
        .iter()
        .map(|&c| {
            try_claim_in(&claims, c)
                .unwrap()
                .expect("a fresh claim directory")
        })
        .collect();
    let _sharer = share_least_used_in(&claims, &allowed[..1], 0)
        .unwrap()
        .expect("a free share slot");
    let out = dir.join("out");
    let o = run_with_claims(&claims, &out, &id, &[]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let p = placement(&out);
    assert_eq!(p["wait"], "block", "{p}");
    assert!(
        p["reason"]
            .as_str()
            .unwrap()
            .contains("other runs hold them"),
        "{p}"
    );
    if allowed.len() >= 2 {
        // The CPU with fewer sharers is an owned one without sharers.
        assert_ne!(p["plant_cpu"].as_u64(), Some(allowed[0] as u64), "{p}");
    }
}

#[test]
fn a_claim_directory_that_cannot_be_used_leaves_the_run_unpinned_and_says_why() {
    let (dir, id) = scratch("place-noclaims");
    // A file where the claim directory should be: no claim file can be made in it.
    let claims = dir.join("not-a-directory");
    std::fs::write(&claims, b"").unwrap();
    let out = dir.join("out");
    let o = run_with_claims(&claims, &out, &id, &[]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let p = placement(&out);
    assert!(
        p["plant_cpu"].is_null() && p["controller_cpu"].is_null(),
        "{p}"
    );
    assert_eq!(p["wait"], "hybrid", "{p}");
    assert!(
        p["reason"].as_str().unwrap().contains("cannot be used"),
        "{p}"
    );
}

#[test]
fn claim_files_planted_as_links_to_a_file_of_this_user_leave_it_untouched_and_the_run_unpinned() {
    use std::os::unix::fs::PermissionsExt;
    let (dir, id) = scratch("place-planted");
    // What another user could leave in a shared claim directory: each claim file a link to a
    // file of this user (and a dangling one), in the hope that the run opens and chmods it.
    let victim = dir.join("secret");
    std::fs::write(&victim, b"private").unwrap();
    std::fs::set_permissions(&victim, std::fs::Permissions::from_mode(0o600)).unwrap();
    let claims = dir.join("claims");
    std::fs::create_dir(&claims).unwrap();
    std::fs::set_permissions(&claims, std::fs::Permissions::from_mode(0o700)).unwrap();
    for c in allowed_cpus() {
        std::os::unix::fs::symlink(&victim, claims.join(format!("cpu{c}.lock"))).unwrap();
    }
    let out = dir.join("out");
    let o = run_with_claims(&claims, &out, &id, &[]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let mode = std::fs::metadata(&victim).unwrap().permissions().mode() & 0o7777;
    assert_eq!(mode, 0o600, "the link's target keeps its mode");
    assert_eq!(std::fs::read(&victim).unwrap(), b"private");
    let p = placement(&out);
    assert!(
        p["plant_cpu"].is_null() && p["controller_cpu"].is_null(),
        "{p}"
    );
    let reason = p["reason"].as_str().unwrap();
    assert!(
        reason.contains("cannot be used") && reason.contains("symbolic link"),
        "{p}"
    );
}
