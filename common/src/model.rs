//! The immutable robot description.
//!
//! A [`RobotModel`] is a serial chain of revolute joints moving in a plane: joint i sits at the
//! tip of link i−1 (joint 1 at the world origin), turns about the plane normal z, and carries link
//! i of length `length`, centre of mass at distance `com` along the link, mass `mass` and
//! rotational inertia `inertia` about its centre of mass. The task point is the tip of the last
//! link. Gravity is a world-frame vector in the plane (zero for a horizontal arm). Per-step
//! buffers live in [`crate::dynamics::RobotData`], never here.

use serde::{Deserialize, Serialize};

/// Largest number of links a model may have. Runs are further limited by the wire format to
/// [`crate::msg::MAX_DOF`] joints (checked by the configuration); longer chains serve the
/// dynamics benchmarks.
pub const MAX_LINKS: usize = 64;

/// One link of a planar serial chain (SI units).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Link {
    /// Distance from this link's joint to the next joint (or the tip), m.
    pub length: f64,
    /// Distance from this link's joint to its centre of mass, along the link, m.
    pub com: f64,
    /// Mass, kg.
    pub mass: f64,
    /// Rotational inertia about the centre of mass, about z, kg·m².
    pub inertia: f64,
}

/// Feasible actuator torque interval of one joint, N·m.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct TorqueLimit {
    /// Lowest torque the actuator can apply, N·m.
    pub lower: f64,
    /// Highest torque the actuator can apply, N·m.
    pub upper: f64,
}

impl TorqueLimit {
    /// Clamps `tau` into the interval; returns the clamped value and whether it was outside.
    #[inline]
    pub fn clamp(&self, tau: f64) -> (f64, bool) {
        if tau > self.upper {
            (self.upper, true)
        } else if tau < self.lower {
            (self.lower, true)
        } else {
            (tau, false)
        }
    }
}

/// A model that cannot be simulated.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ModelError {
    /// No link, or more than the wire format carries.
    #[error("a robot needs 2 to {max} links, got {got}")]
    DofOutOfRange {
        /// Links given.
        got: usize,
        /// Largest supported count.
        max: usize,
    },
    /// A link parameter breaks a physical rule.
    #[error("link {link}: {field} = {value} is invalid: {rule}")]
    BadLink {
        /// 1-based link index.
        link: usize,
        /// Field name.
        field: &'static str,
        /// Value given.
        value: f64,
        /// The rule it breaks.
        rule: &'static str,
    },
    /// A torque limit with lower > upper or a non-finite bound.
    #[error(
        "joint {joint}: torque limit [{lower}, {upper}] is invalid: need finite lower < upper"
    )]
    BadLimit {
        /// 1-based joint index.
        joint: usize,
        /// Lower bound given.
        lower: f64,
        /// Upper bound given.
        upper: f64,
    },
    /// The limit list does not have one entry per joint.
    #[error("{got} torque limits given for {dof} joints")]
    LimitCount {
        /// Entries given.
        got: usize,
        /// Joints in the model.
        dof: usize,
    },
    /// Gravity with a non-finite component.
    #[error("gravity must be finite, got [{0}, {1}]")]
    BadGravity(f64, f64),
}

/// Immutable description of a planar serial manipulator with revolute joints.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RobotModel {
    name: String,
    links: Vec<Link>,
    gravity: [f64; 2],
    torque_limits: Vec<Option<TorqueLimit>>,
}

impl RobotModel {
    /// Builds and validates a model. `torque_limits` has one entry per joint (`None`: unlimited).
    ///
    /// Fails when there are fewer than 2 or more than [`MAX_LINKS`] links, when a length, mass or
    /// inertia is not finite and positive (a centre of mass may sit anywhere on the link line,
    /// but must be finite), or when a limit is inverted.
    pub fn new(
        name: impl Into<String>,
        links: Vec<Link>,
        gravity: [f64; 2],
        torque_limits: Vec<Option<TorqueLimit>>,
    ) -> Result<Self, ModelError> {
        if links.len() < 2 || links.len() > MAX_LINKS {
            return Err(ModelError::DofOutOfRange {
                got: links.len(),
                max: MAX_LINKS,
            });
        }
        if torque_limits.len() != links.len() {
            return Err(ModelError::LimitCount {
                got: torque_limits.len(),
                dof: links.len(),
            });
        }
        for (i, l) in links.iter().enumerate() {
            let bad = |field, value, rule| ModelError::BadLink {
                link: i + 1,
                field,
                value,
                rule,
            };
            if !(l.length.is_finite() && l.length > 0.0) {
                return Err(bad("length", l.length, "must be finite and > 0"));
            }
            if !l.com.is_finite() {
                return Err(bad("com", l.com, "must be finite"));
            }
            if !(l.mass.is_finite() && l.mass > 0.0) {
                return Err(bad("mass", l.mass, "must be finite and > 0"));
            }
            if !(l.inertia.is_finite() && l.inertia > 0.0) {
                return Err(bad("inertia", l.inertia, "must be finite and > 0"));
            }
        }
        for (j, lim) in torque_limits.iter().enumerate() {
            if let Some(lim) = lim {
                if !(lim.lower.is_finite() && lim.upper.is_finite() && lim.lower < lim.upper) {
                    return Err(ModelError::BadLimit {
                        joint: j + 1,
                        lower: lim.lower,
                        upper: lim.upper,
                    });
                }
            }
        }
        if !(gravity[0].is_finite() && gravity[1].is_finite()) {
            return Err(ModelError::BadGravity(gravity[0], gravity[1]));
        }
        Ok(Self {
            name: name.into(),
            links,
            gravity,
            torque_limits,
        })
    }

    /// The planar 3-DOF arm of the paper's Table 1, horizontal (g = 0), joint 1 limited to
    /// ±200 N·m as in the paper's Figs. 2–3.
    pub fn paper_3r() -> Self {
        let link = |length, com, mass, inertia| Link {
            length,
            com,
            mass,
            inertia,
        };
        Self::new(
            "paper-3r",
            vec![
                link(0.3, 0.15, 20.0, 0.15),
                link(0.25, 0.125, 10.0, 0.0521),
                link(0.2, 0.1, 10.0, 0.0333),
            ],
            [0.0, 0.0],
            vec![
                Some(TorqueLimit {
                    lower: -200.0,
                    upper: 200.0,
                }),
                None,
                None,
            ],
        )
        .expect("Table 1 parameters are valid")
    }

    /// A benchmark arm: `n` equal slender links (inertia m l²/12, centre of mass at mid-length)
    /// of total reach 0.75 m and total mass 40 kg, gravity (0, −9.81) m/s², no torque limits.
    /// Fails like [`RobotModel::new`] for n outside 2..=[`MAX_LINKS`].
    pub fn uniform_chain(n: usize) -> Result<Self, ModelError> {
        let length = 0.75 / n as f64;
        let mass = 40.0 / n as f64;
        let link = Link {
            length,
            com: 0.5 * length,
            mass,
            inertia: mass * length * length / 12.0,
        };
        Self::new(
            format!("chain-{n}"),
            vec![link; n],
            [0.0, -9.81],
            vec![None; n],
        )
    }

    /// Model name (free text from the configuration).
    pub fn name(&self) -> &str {
        &self.name
    }

    /// Number of joints n.
    #[inline]
    pub fn dof(&self) -> usize {
        self.links.len()
    }

    /// Task-space dimension m: the planar tip position, 2.
    #[inline]
    pub fn task_dim(&self) -> usize {
        2
    }

    /// Degree of redundancy r = n − m (0 when the arm is not redundant).
    #[inline]
    pub fn redundancy(&self) -> usize {
        self.dof().saturating_sub(self.task_dim())
    }

    /// The links, base first.
    pub fn links(&self) -> &[Link] {
        &self.links
    }

    /// Gravity acceleration in the world frame, m/s².
    pub fn gravity(&self) -> [f64; 2] {
        self.gravity
    }

    /// Per-joint torque limits (`None`: unlimited).
    pub fn torque_limits(&self) -> &[Option<TorqueLimit>] {
        &self.torque_limits
    }

    /// True when at least one joint has a torque limit.
    pub fn has_torque_limits(&self) -> bool {
        self.torque_limits.iter().any(Option::is_some)
    }

    /// The same arm with every actuator unlimited.
    #[must_use]
    pub fn without_torque_limits(&self) -> Self {
        Self {
            torque_limits: vec![None; self.dof()],
            ..self.clone()
        }
    }

    /// Clamps `tau` (length n) in place to the actuator limits; returns the bit mask of the
    /// joints that were outside their interval (bit i: joint i+1). Allocates nothing.
    pub fn clamp_torque_mut(&self, tau: &mut [f64]) -> u32 {
        debug_assert_eq!(tau.len(), self.dof());
        let mut mask = 0;
        for (i, (t, lim)) in tau.iter_mut().zip(&self.torque_limits).enumerate() {
            if let Some(lim) = lim {
                let (c, sat) = lim.clamp(*t);
                *t = c;
                if sat {
                    mask |= 1 << i;
                }
            }
        }
        mask
    }

    /// Bit mask of the joints whose torque in `tau` lies outside their interval. Allocates
    /// nothing.
    pub fn limit_violations(&self, tau: &[f64]) -> u32 {
        let mut mask = 0;
        for (i, (t, lim)) in tau.iter().zip(&self.torque_limits).enumerate() {
            if let Some(lim) = lim {
                if lim.clamp(*t).1 {
                    mask |= 1 << i;
                }
            }
        }
        mask
    }

    /// Bit mask of the joints whose torque in `tau` sits at or beyond a bound of their interval.
    pub fn at_limit(&self, tau: &[f64]) -> u32 {
        let mut mask = 0;
        for (i, (t, lim)) in tau.iter().zip(&self.torque_limits).enumerate() {
            if let Some(lim) = lim {
                if *t >= lim.upper || *t <= lim.lower {
                    mask |= 1 << i;
                }
            }
        }
        mask
    }

    /// A 64-bit FNV-1a hash of the model (links, gravity, limits; not the name), computed over
    /// its canonical bincode encoding. Both sides of a run compare it at the handshake.
    pub fn hash(&self) -> u64 {
        let canonical = (&self.links, &self.gravity, &self.torque_limits);
        let bytes = bincode::serde::encode_to_vec(canonical, bincode::config::standard())
            .expect("encoding plain numbers into a Vec cannot fail");
        fnv1a(&bytes)
    }
}

/// 64-bit FNV-1a over `bytes`.
pub fn fnv1a(bytes: &[u8]) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for b in bytes {
        h ^= u64::from(*b);
        h = h.wrapping_mul(0x0000_0100_0000_01b3);
    }
    h
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn paper_arm_matches_table_1() {
        let m = RobotModel::paper_3r();
        assert_eq!(m.dof(), 3);
        assert_eq!(m.redundancy(), 1);
        assert_eq!(m.links()[1].inertia, 0.0521);
        assert_eq!(
            m.torque_limits()[0],
            Some(TorqueLimit {
                lower: -200.0,
                upper: 200.0
            })
        );
    }

    #[test]
    fn hash_changes_with_limits_and_parameters_not_name() {
        let a = RobotModel::paper_3r();
        let b = a.without_torque_limits();
        assert_ne!(a.hash(), b.hash());
        let mut links = a.links().to_vec();
        links[2].mass += 1e-12;
        let c = RobotModel::new("x", links, a.gravity(), a.torque_limits().to_vec()).unwrap();
        assert_ne!(a.hash(), c.hash());
        let d = RobotModel::new(
            "other",
            a.links().to_vec(),
            a.gravity(),
            a.torque_limits().to_vec(),
        )
        .unwrap();
        assert_eq!(a.hash(), d.hash());
    }

    #[test]
    fn rejects_bad_models() {
        let a = RobotModel::paper_3r();
        let mut links = a.links().to_vec();
        links[1].mass = -1.0;
        let e = RobotModel::new("x", links, [0.0; 2], vec![None; 3]).unwrap_err();
        assert!(e.to_string().contains("link 2: mass = -1"), "{e}");
        let e = RobotModel::new(
            "x",
            a.links().to_vec(),
            [0.0; 2],
            vec![
                Some(TorqueLimit {
                    lower: 5.0,
                    upper: -5.0,
                }),
                None,
                None,
            ],
        )
        .unwrap_err();
        assert!(matches!(e, ModelError::BadLimit { joint: 1, .. }));
        assert!(RobotModel::new("x", a.links()[..1].to_vec(), [0.0; 2], vec![None]).is_err());
        assert!(RobotModel::new("x", a.links().to_vec(), [f64::NAN, 0.0], vec![None; 3]).is_err());
    }

    #[test]
    fn uniform_chain_has_the_stated_reach_and_mass() {
        let m = RobotModel::uniform_chain(7).unwrap();
        let reach: f64 = m.links().iter().map(|l| l.length).sum();
        let mass: f64 = m.links().iter().map(|l| l.mass).sum();
        assert!((reach - 0.75).abs() < 1e-15 && (mass - 40.0).abs() < 1e-12);
        assert!(!m.has_torque_limits());
        assert!(RobotModel::uniform_chain(1).is_err());
    }

    #[test]
    fn clamp_reports_mask() {
        let m = RobotModel::paper_3r();
        let mut tau = [250.0, 1e6, -3.0];
        assert_eq!(m.clamp_torque_mut(&mut tau), 0b001);
        assert_eq!(tau, [200.0, 1e6, -3.0]);
        let mut tau = [-250.0, 0.0, 0.0];
        assert_eq!(m.clamp_torque_mut(&mut tau), 0b001);
        assert_eq!(tau[0], -200.0);
    }
}
