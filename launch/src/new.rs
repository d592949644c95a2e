//! `cosim new controller NAME`: writes a crate for a controller of one's own, ready to build
//! against a cosim checkout.
//!
//! What makes such a crate build in seconds rather than tens of minutes is that cargo finds
//! its dependencies already compiled, which needs the same compiler inputs each time: the
//! same versions (the checkout's Cargo.lock, copied), the same profile settings and `[env]`
//! (the checkout's, copied), and one target directory (the checkout's, named in the crate's
//! `.cargo/config.toml`). Cargo keys the units of a crate outside cosim's workspace apart from
//! the workspace's own (the cosim crates by their path relative to the workspace root, and,
//! measured with cargo 1.95, the registry dependencies too, though their features and
//! profiles are the same), so the first such crate built against a checkout compiles its
//! dependencies once (about 4 minutes on two cores); every later one compiles only itself.

use std::path::{Path, PathBuf};

use anyhow::{bail, Context};

/// The source of the generated `src/main.rs`; `{{name}}` stands for the crate's name.
const MAIN_RS: &str = include_str!("../templates/controller/main.rs");

/// The crates of cosim a controller depends on, with their directories in a checkout.
const COSIM_CRATES: [(&str, &str); 2] = [
    ("cosim-controller", "controller"),
    ("cosim-common", "common"),
];

/// The registry dependencies the template uses, each taken from the checkout's
/// `[workspace.dependencies]` so that it is the version and the features cosim's types use.
const SHARED_DEPENDENCIES: [(&str, &str); 2] = [
    (
        "nalgebra",
        "the version cosim's API uses (DVector, Matrix3, Vector3 in its signatures)",
    ),
    ("serde", "the parameters' Deserialize"),
];

/// What `cosim new controller` is asked to write.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct NewControllerOptions {
    /// The crate's name (and its binary's).
    pub name: String,
    /// The crate's directory, which must not exist yet.
    pub dir: PathBuf,
    /// The cosim checkout to build against.
    pub cosim: PathBuf,
}

/// What was written, for the message that says so.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct NewController {
    /// The crate's directory.
    pub dir: PathBuf,
    /// The files written, relative to `dir`, each with what it is for.
    pub files: Vec<(PathBuf, String)>,
    /// The checkout it builds against, absolute.
    pub cosim: PathBuf,
    /// The shared target directory (the checkout's).
    pub target_dir: PathBuf,
}

impl NewController {
    /// The binary the crate's release build makes.
    pub fn binary(&self, name: &str) -> PathBuf {
        self.target_dir.join("release").join(name)
    }
}

/// The checkout this `cosim` was built from, if it is still there: the directory above the
/// launcher crate's at compile time, checked to be a cosim checkout now.
pub fn default_checkout() -> anyhow::Result<PathBuf> {
    let built_from = Path::new(env!("CARGO_MANIFEST_DIR"));
    let Some(root) = built_from.parent() else {
        bail!("cannot tell which cosim checkout this cosim was built from: give --cosim PATH");
    };
    check_checkout(root).with_context(|| {
        format!(
            "this cosim was built from {}, which is not a cosim checkout any more: \
             give --cosim PATH, the directory of your cosim checkout",
            root.display()
        )
    })?;
    Ok(root.to_path_buf())
}

/// Checks that `root` is a cosim checkout: a workspace whose `common` and `controller`
/// directories hold the crates a controller depends on.
pub fn check_checkout(root: &Path) -> anyhow::Result<()> {
    let manifest = root.join("Cargo.toml");
    let text = std::fs::read_to_string(&manifest)
        .with_context(|| format!("cannot read {}", manifest.display()))?;
    let table: toml::Table =
        toml::from_str(&text).with_context(|| format!("{}: not TOML", manifest.display()))?;
    if !table.contains_key("workspace") {
        bail!("{} has no [workspace]", manifest.display());
    }
    for (krate, dir) in COSIM_CRATES {
        let m = root.join(dir).join("Cargo.toml");
        let name = std::fs::read_to_string(&m)
            .ok()
            .and_then(|t| toml::from_str::<toml::Table>(&t).ok())
            .and_then(|t| t.get("package")?.get("name")?.as_str().map(String::from));
        if name.as_deref() != Some(krate) {
            bail!("{} is not the manifest of {krate}", m.display());
        }
    }
    Ok(())
}

/// Rust's keywords and the names cargo refuses for a package or a binary.
const RESERVED: &str =
    "as async await break const continue crate dyn else enum extern false fn for if impl in \
    let loop match mod move mut pub ref return self static struct super trait true type \
    unsafe use where while abstract become box do final gen macro override priv try typeof \
    unsized virtual yield alloc core std test proc-macro proc_macro build deps examples \
    incremental debug release";

/// Checks `name` as the name of a package and its binary: ASCII lower-case letters, digits,
/// `-` and `_`, starting with a letter, at most 64 characters, not a keyword or a name
/// cargo reserves.
pub fn check_crate_name(name: &str) -> anyhow::Result<()> {
    let rule = "a crate name is lower-case ASCII letters, digits, '-' and '_', starting with a \
                letter, e.g. my-controller";
    if name.is_empty() {
        bail!("the name is empty: {rule}");
    }
    if name.len() > 64 {
        bail!("{name:?} is {} characters long: at most 64", name.len());
    }
    if let Some(c) = name
        .chars()
        .find(|c| !(c.is_ascii_lowercase() || c.is_ascii_digit() || matches!(c, '-' | '_')))
    {
        bail!("{name:?} has {c:?}: {rule}");
    }
    if !name.starts_with(|c: char| c.is_ascii_lowercase()) {
        bail!("{name:?} does not start with a letter: {rule}");
    }
    if RESERVED.split_whitespace().any(|r| r == name) {
        bail!("{name:?} is a Rust keyword or a name cargo reserves: choose another");
    }
    Ok(())
}

/// The names in the checkout that a new crate's name must not take: its packages (those of
/// Cargo.lock, cosim's and its dependencies') and the binaries of its members, which share
/// the target directory with the new one.
fn names_taken(cosim: &Path) -> anyhow::Result<Vec<(String, &'static str)>> {
    let mut taken = Vec::new();
    let lock = cosim.join("Cargo.lock");
    let text = std::fs::read_to_string(&lock)
        .with_context(|| format!("cannot read {}", lock.display()))?;
    let lock_table: toml::Table =
        toml::from_str(&text).with_context(|| format!("{}: not TOML", lock.display()))?;
    for p in lock_table
        .get("package")
        .and_then(toml::Value::as_array)
        .into_iter()
        .flatten()
    {
        if let Some(n) = p.get("name").and_then(toml::Value::as_str) {
            taken.push((n.to_string(), "a package cosim builds"));
        }
    }
    let root: toml::Table = toml::from_str(&std::fs::read_to_string(cosim.join("Cargo.toml"))?)?;
    let members = root
        .get("workspace")
        .and_then(|w| w.get("members"))
        .and_then(toml::Value::as_array)
        .cloned()
        .unwrap_or_default();
    for m in members.iter().filter_map(toml::Value::as_str) {
        let dir = cosim.join(m);
        let Ok(text) = std::fs::read_to_string(dir.join("Cargo.toml")) else {
            continue;
        };
        let Ok(t) = toml::from_str::<toml::Table>(&text) else {
            continue;
        };
        if let Some(n) = t.get("package").and_then(|p| p.get("name")?.as_str()) {
            if dir.join("src/main.rs").exists() {
                taken.push((n.to_string(), "a binary of cosim's"));
            }
        }
        for b in t
            .get("bin")
            .and_then(toml::Value::as_array)
            .into_iter()
            .flatten()
        {
            if let Some(n) = b.get("name").and_then(toml::Value::as_str) {
                taken.push((n.to_string(), "a binary of cosim's"));
            }
        }
    }
    Ok(taken)
}

/// The checkout's `[workspace.dependencies]` entry of `name`, as an inline TOML value.
fn workspace_dependency(root: &toml::Table, name: &str) -> anyhow::Result<String> {
    let v = root
        .get("workspace")
        .and_then(|w| w.get("dependencies"))
        .and_then(|d| d.get(name))
        .with_context(|| format!("the checkout's Cargo.toml has no workspace dependency {name}"))?;
    Ok(v.to_string())
}

/// The checkout's `[profile]` tables, with, for each cosim crate the new crate depends on,
/// the keys that `[profile.P.package."*"]` sets for non-members given the values cosim's
/// workspace gives its members (a path dependency is not a member of the new workspace), so
/// that the cosim crates are compiled as in cosim's own build.
fn profiles(root: &toml::Table) -> toml::Table {
    let Some(toml::Value::Table(profiles)) = root.get("profile") else {
        return toml::Table::new();
    };
    let mut profiles = profiles.clone();
    for (profile_name, profile) in profiles.iter_mut() {
        let Some(profile) = profile.as_table_mut() else {
            continue;
        };
        let Some(star) = profile
            .get("package")
            .and_then(|p| p.get("*"))
            .and_then(toml::Value::as_table)
            .cloned()
        else {
            continue;
        };
        let mut member = toml::Table::new();
        for key in star.keys() {
            let value = profile
                .get(key)
                .cloned()
                .or_else(|| default_setting(profile_name, key));
            if let Some(v) = value {
                member.insert(key.clone(), v);
            }
        }
        if member.is_empty() {
            continue;
        }
        if let Some(toml::Value::Table(packages)) = profile.get_mut("package") {
            for (krate, _) in COSIM_CRATES {
                packages
                    .entry(krate)
                    .or_insert_with(|| toml::Value::Table(member.clone()));
            }
        }
    }
    profiles
}

/// Cargo's default of a key of the release or dev profile, where cosim's leaves it unset.
fn default_setting(profile: &str, key: &str) -> Option<toml::Value> {
    match (profile, key) {
        ("release", "debug") => Some(toml::Value::Boolean(false)),
        ("release", "opt-level") => Some(toml::Value::Integer(3)),
        ("dev", "debug") => Some(toml::Value::Boolean(true)),
        ("dev", "opt-level") => Some(toml::Value::Integer(0)),
        _ => None,
    }
}

/// The generated Cargo.toml.
fn cargo_toml(name: &str, cosim: &Path, root: &toml::Table) -> anyhow::Result<String> {
    let package = root.get("workspace").and_then(|w| w.get("package"));
    let field = |k: &str, default: &str| {
        package
            .and_then(|p| p.get(k))
            .and_then(toml::Value::as_str)
            .unwrap_or(default)
            .to_string()
    };
    let (edition, rust_version) = (field("edition", "2021"), field("rust-version", ""));
    let path_str = |p: &Path| toml::Value::String(p.display().to_string()).to_string();
    let mut s = format!(
        "# A cosim controller of your own, written by `cosim new controller {name}`.\n\
         #\n\
         # It builds against the cosim checkout at {cosim}: the cosim crates by path, nalgebra\n\
         # and serde as cosim's workspace has them, cosim's Cargo.lock (copied: the same\n\
         # versions) and cosim's profiles (below), into cosim's target directory (named in\n\
         # .cargo/config.toml), so that cargo reuses the dependencies cosim's own build\n\
         # compiled. To build against another checkout, change the paths here and there.\n\
         \n\
         [package]\n\
         name = \"{name}\"\n\
         version = \"0.1.0\"\n\
         edition = \"{edition}\"\n",
        cosim = cosim.display()
    );
    if !rust_version.is_empty() {
        s += &format!("rust-version = \"{rust_version}\"\n");
    }
    s += "publish = false\n\n[dependencies]\n";
    for (krate, dir) in COSIM_CRATES {
        s += &format!("{krate} = {{ path = {} }}\n", path_str(&cosim.join(dir)));
    }
    for (dep, why) in SHARED_DEPENDENCIES {
        s += &format!("# {why}\n{dep} = {}\n", workspace_dependency(root, dep)?);
    }
    s += "\n# A workspace of its own, also where it sits inside another one.\n[workspace]\n";
    let profiles = profiles(root);
    if !profiles.is_empty() {
        let mut wrapper = toml::Table::new();
        wrapper.insert("profile".into(), toml::Value::Table(profiles));
        s += "\n# cosim's profiles, so that the dependencies are compiled with the settings of cosim's\n\
              # build (and found compiled); the cosim crates get the settings cosim gives its members.\n";
        s += &toml::to_string(&wrapper).context("cannot write the profiles")?;
    }
    Ok(s)
}

/// The generated `.cargo/config.toml`: the checkout's target directory, and what the
/// checkout's own `.cargo/config.toml` sets (its `[env]` reaches the compiler: a dependency
/// built without it would be compiled again, and cosim's next build would compile it back).
fn cargo_config(name: &str, cosim: &Path, target_dir: &Path) -> anyhow::Result<String> {
    let target = toml::Value::String(target_dir.display().to_string());
    let mut s = format!(
        "# The checkout's target directory, so that what cosim's build compiled is not compiled\n\
         # again; the binary is {bin}.\n\
         # (CARGO_TARGET_DIR, where set, overrides this.)\n",
        bin = target_dir.join("release").join(name).display(),
    );
    let theirs_path = cosim.join(".cargo/config.toml");
    let theirs = match std::fs::read_to_string(&theirs_path) {
        Ok(t) => t,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => String::new(),
        Err(e) => return Err(e).context(format!("cannot read {}", theirs_path.display())),
    };
    let table: toml::Table =
        toml::from_str(&theirs).with_context(|| format!("{}: not TOML", theirs_path.display()))?;
    if theirs.trim().is_empty() {
        s += &format!("[build]\ntarget-dir = {target}\n");
    } else if !table.contains_key("build") {
        s += &format!(
            "[build]\ntarget-dir = {target}\n\n\
             # The rest is cosim's {}, as it was when this was written.\n\n{theirs}",
            theirs_path.display()
        );
    } else {
        // Their [build] table with the target directory set: one table, their comments lost.
        let mut table = table;
        if let Some(toml::Value::Table(build)) = table.get_mut("build") {
            build.insert("target-dir".into(), target);
        }
        s += &format!(
            "# With the settings of cosim's {}, as they were when this was written.\n",
            theirs_path.display()
        );
        s += &toml::to_string(&table).context("cannot write .cargo/config.toml")?;
    }
    Ok(s)
}

/// Writes the crate: Cargo.toml, Cargo.lock, .cargo/config.toml, src/main.rs. Refuses a
/// name that is not a crate name or is taken by the checkout, and a directory that exists.
pub fn new_controller(opts: &NewControllerOptions) -> anyhow::Result<NewController> {
    let name = opts.name.as_str();
    check_crate_name(name)?;
    check_checkout(&opts.cosim)
        .with_context(|| format!("--cosim {}: not a cosim checkout", opts.cosim.display()))?;
    let cosim = std::fs::canonicalize(&opts.cosim)
        .with_context(|| format!("cannot resolve {}", opts.cosim.display()))?;
    if let Some((_, what)) = names_taken(&cosim)?.into_iter().find(|(n, _)| n == name) {
        bail!(
            "{name:?} is {what} (in {}): choose another name",
            cosim.display()
        );
    }
    let dir = &opts.dir;
    if dir.symlink_metadata().is_ok() {
        bail!(
            "{} exists already: give a new directory (--dir DIR) or remove it",
            dir.display()
        );
    }
    let root_text = std::fs::read_to_string(cosim.join("Cargo.toml"))?;
    let root: toml::Table = toml::from_str(&root_text)?;
    let lock = std::fs::read_to_string(cosim.join("Cargo.lock"))
        .with_context(|| format!("cannot read {}/Cargo.lock", cosim.display()))?;
    let target_dir = cosim.join("target");
    let files: Vec<(PathBuf, String, String)> = vec![
        (
            "Cargo.toml".into(),
            cargo_toml(name, &cosim, &root)?,
            "the cosim crates by path, nalgebra and serde as cosim has them, cosim's profiles"
                .into(),
        ),
        (
            "Cargo.lock".into(),
            lock,
            "cosim's: the dependency versions cosim's build compiled".into(),
        ),
        (
            ".cargo/config.toml".into(),
            cargo_config(name, &cosim, &target_dir)?,
            format!(
                "target-dir = {}, and the [env] of cosim's .cargo/config.toml",
                target_dir.display()
            ),
        ),
        (
            "src/main.rs".into(),
            MAIN_RS.replace("{{name}}", name),
            "the law (computed-torque joint control): yours goes in `compute`".into(),
        ),
    ];
    if let Some(parent) = dir.parent().filter(|p| !p.as_os_str().is_empty()) {
        std::fs::create_dir_all(parent)
            .with_context(|| format!("cannot create {}", parent.display()))?;
    }
    // Fails if the directory appeared in the meantime: nothing is ever overwritten.
    std::fs::create_dir(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    for (path, text, _) in &files {
        let p = dir.join(path);
        if let Some(parent) = p.parent() {
            std::fs::create_dir_all(parent)
                .with_context(|| format!("cannot create {}", parent.display()))?;
        }
        std::fs::write(&p, text).with_context(|| format!("cannot write {}", p.display()))?;
    }
    Ok(NewController {
        dir: dir.clone(),
        files: files.into_iter().map(|(p, _, what)| (p, what)).collect(),
        cosim,
        target_dir,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn crate_names_that_cargo_would_refuse_are_refused_with_the_rule() {
        for good in ["my-controller", "pd2", "a_b-c"] {
            check_crate_name(good).unwrap();
        }
        for (bad, says) in [
            ("", "empty"),
            ("My-Law", "'M'"),
            ("2fast", "start with a letter"),
            ("-x", "start with a letter"),
            ("my law", "' '"),
            ("über", "'ü'"),
            ("fn", "keyword"),
            ("test", "reserves"),
            ("deps", "reserves"),
        ] {
            let e = check_crate_name(bad).unwrap_err().to_string();
            assert!(e.contains(says), "{bad:?}: {e}");
        }
        let long = "a".repeat(65);
        assert!(check_crate_name(&long)
            .unwrap_err()
            .to_string()
            .contains("at most 64"));
    }

    #[test]
    fn the_checkout_this_cosim_was_built_from_is_found_and_checked() {
        let root = default_checkout().unwrap();
        assert!(root.join("common/Cargo.toml").exists());
        let e = check_checkout(&root.join("docs")).unwrap_err().to_string();
        assert!(e.contains("cannot read"), "{e}");
    }

    #[test]
    fn the_cosim_crates_get_the_profile_settings_of_members() {
        let root: toml::Table = toml::from_str(
            "[profile.release]\ndebug = \"line-tables-only\"\n\
             [profile.release.package.\"*\"]\ndebug = false\n\
             [profile.dev]\nopt-level = 1\n[profile.dev.package.\"*\"]\nopt-level = 2\n",
        )
        .unwrap();
        let p = profiles(&root);
        let release = &p["release"]["package"];
        assert_eq!(release["*"]["debug"].as_bool(), Some(false));
        assert_eq!(
            release["cosim-common"]["debug"].as_str(),
            Some("line-tables-only")
        );
        assert_eq!(
            p["dev"]["package"]["cosim-controller"]["opt-level"].as_integer(),
            Some(1)
        );
    }
}
