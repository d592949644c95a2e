//! The `[controller]` parameters of the built-in laws, read from the run configuration's
//! [`ControllerSection`] and checked against the robot: the configuration itself does not know
//! them (the plant never reads them).
//!
//! The built-in laws share one section: `kp`, `kv`, `knull`, `kappa` and `null_goal` drive
//! [`crate::kdc::Kdc`] (eqs. 22–24, used by `clip` and `reconstruct`); `kp`, `kv` and
//! `null_damping` drive [`crate::rac::ResolvedAcceleration`]. A key none of them knows is
//! refused, with the file, line and key.

use cosim_common::formats::config::{ConfigError, ControllerSection, RunConfig};
use cosim_common::physics::model::RobotModel;
use serde::{Deserialize, Serialize};

/// `[controller]` of the built-in laws.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BuiltinParams {
    /// K_p, diagonal, one per task axis, 1/s².
    pub kp: Vec<f64>,
    /// K_v, diagonal, one per task axis, 1/s.
    pub kv: Vec<f64>,
    /// K_null, diagonal, one per null coordinate (r = n − m entries), 1/s.
    pub knull: Vec<f64>,
    /// κ of eq. 24, gain of the null goal's gradient.
    pub kappa: f64,
    /// Joint damping of the null motion used by the `resolved-acceleration` controller, 1/s
    /// (default 10).
    #[serde(default = "default_null_damping")]
    pub null_damping: f64,
    /// What the null motion pursues (eq. 24): "manipulability" (default, q̇_null,d = κ Nᵀ∇m),
    /// "joint-centre" (κ Nᵀ∇φ with φ = −½ Σ ((q_i − c_i)/(u_i − l_i))² over the joints with
    /// position limits, c_i the centre of [l_i, u_i]) or "zero" (q̇_null,d = 0).
    #[serde(default)]
    pub null_goal: NullGoal,
}

/// The goal of the null motion; see [`BuiltinParams::null_goal`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum NullGoal {
    /// Climb the manipulability gradient (eq. 24).
    #[default]
    Manipulability,
    /// Move the joints towards the centres of their position ranges.
    JointCentre,
    /// No null motion wanted.
    Zero,
}

fn default_null_damping() -> f64 {
    10.0
}

impl BuiltinParams {
    /// Reads and checks the parameters of `cfg` for `model`: K_p and K_v need one entry per
    /// task axis (m), K_null one per null coordinate (r = n − m), every gain finite and ≥ 0,
    /// κ finite, the damping finite and ≥ 0.
    pub fn from_config(cfg: &RunConfig, model: &RobotModel) -> Result<Self, ConfigError> {
        Self::from_section(&cfg.controller, model)
    }

    /// [`BuiltinParams::from_config`] on the section alone.
    pub fn from_section(
        section: &ControllerSection,
        model: &RobotModel,
    ) -> Result<Self, ConfigError> {
        let p: Self = section.parse()?;
        let (m, r) = (model.task_dim(), model.redundancy());
        for (name, v, len, per) in [
            ("kp", &p.kp, m, "task axis"),
            ("kv", &p.kv, m, "task axis"),
            ("knull", &p.knull, r, "null coordinate, r = n − m"),
        ] {
            if v.len() != len {
                return Err(section.invalid(
                    name,
                    format!("needs {len} entries (one per {per}), got {}", v.len()),
                ));
            }
            if let Some(x) = v.iter().find(|x| !(x.is_finite() && **x >= 0.0)) {
                return Err(section.invalid(name, format!("{x} must be finite and ≥ 0")));
            }
        }
        if !p.kappa.is_finite() {
            return Err(section.invalid("kappa", "must be finite"));
        }
        if !(p.null_damping.is_finite() && p.null_damping >= 0.0) {
            return Err(section.invalid("null_damping", "must be finite and ≥ 0"));
        }
        Ok(p)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::path::Path;

    fn paper_with(from: &str, to: &str) -> Result<BuiltinParams, String> {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs/paper.toml");
        let text = std::fs::read_to_string(&path).unwrap();
        assert!(text.contains(from), "{from:?} not in paper.toml");
        let text = text.replacen(from, to, 1);
        let cfg = RunConfig::from_toml_str(&text, Path::new("edited.toml")).unwrap();
        BuiltinParams::from_config(&cfg, &cfg.model().unwrap()).map_err(|e| e.to_string())
    }

    fn line_of(from: &str) -> usize {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs/paper.toml");
        let text = std::fs::read_to_string(path).unwrap();
        text.lines().position(|l| l.starts_with(from)).unwrap() + 1
    }

    #[test]
    fn the_paper_gains_are_read_from_the_controller_section() {
        let p = paper_with("kappa = 30.0", "kappa = 30.0").unwrap();
        assert_eq!(p.kp, vec![1000.0, 1000.0]);
        assert_eq!(p.knull, vec![100.0]);
        assert_eq!(p.kappa, 30.0);
        assert_eq!(p.null_goal, NullGoal::Manipulability);
    }

    #[test]
    fn an_unknown_key_is_refused_with_the_file_line_and_key() {
        let e = paper_with("kappa = 30.0", "kappa = 30.0\nki = [1.0, 1.0]").unwrap_err();
        let line = line_of("kappa = 30.0") + 1;
        assert!(
            e.contains("edited.toml") && e.contains(&format!("line {line}")) && e.contains("`ki`"),
            "{e}"
        );
    }

    #[test]
    fn a_missing_key_points_at_the_section() {
        let e = paper_with("kappa = 30.0", "").unwrap_err();
        let line = line_of("[controller]");
        assert!(
            e.contains("edited.toml") && e.contains(&format!("line {line}")) && e.contains("kappa"),
            "{e}"
        );
    }

    #[test]
    fn the_table_of_another_controller_is_passed_over_and_read_on_its_own() {
        let extra = "null_goal = \"manipulability\"\n\n[controller.mine]\ngain = 2.5\n";
        let p = paper_with("null_goal = \"manipulability\"\n", extra).unwrap();
        assert_eq!(p.kappa, 30.0);
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs/paper.toml");
        let text = std::fs::read_to_string(&path).unwrap().replacen(
            "null_goal = \"manipulability\"\n",
            extra,
            1,
        );
        let cfg = RunConfig::from_toml_str(&text, Path::new("edited.toml")).unwrap();
        #[derive(serde::Deserialize)]
        #[serde(deny_unknown_fields)]
        struct Mine {
            gain: f64,
        }
        let mine = cfg.controller.sub("mine").unwrap().unwrap();
        assert_eq!(mine.parse::<Mine>().unwrap().gain, 2.5);
        assert!(cfg.controller.sub("yours").unwrap().is_none());
        let bad = text.replacen("gain = 2.5", "gain = 2.5\ngian = 1.0", 1);
        let cfg = RunConfig::from_toml_str(&bad, Path::new("edited.toml")).unwrap();
        let e = cfg.controller.sub("mine").unwrap().unwrap().parse::<Mine>();
        let e = e.err().unwrap().to_string();
        let line = bad.lines().position(|l| l.starts_with("gian")).unwrap() + 1;
        assert!(
            e.contains(&format!("line {line}, controller.mine.gian:")) && e.contains("`gian`"),
            "{e}"
        );
    }

    #[test]
    fn a_value_of_the_wrong_type_names_its_line_key_and_element() {
        let e = paper_with("kv = [10.0, 10.0]", "kv = [10.0, \"ten\"]").unwrap_err();
        let line = line_of("kv = ");
        assert!(
            e.contains("edited.toml")
                && e.contains(&format!("line {line}, controller.kv[1]"))
                && e.contains("expected f64"),
            "{e}"
        );
        let e = paper_with("kappa = 30.0", "kappa = \"high\"").unwrap_err();
        let line = line_of("kappa = ");
        assert!(
            e.contains(&format!("line {line}, controller.kappa:")),
            "{e}"
        );
    }

    #[test]
    fn gain_counts_follow_the_task_and_the_redundancy() {
        let e = paper_with("knull = [100.0]", "knull = [100.0, 1.0]").unwrap_err();
        assert!(
            e.contains("controller.knull") && e.contains("1 entries"),
            "{e}"
        );
        let e = paper_with("kp = [1000.0, 1000.0]", "kp = [1000.0]").unwrap_err();
        assert!(
            e.contains("controller.kp") && e.contains("2 entries"),
            "{e}"
        );
        let e = paper_with("kappa = 30.0", "kappa = inf").unwrap_err();
        assert!(e.contains("controller.kappa"), "{e}");
    }
}
