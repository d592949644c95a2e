//! Desired task trajectories with analytic velocity and acceleration.

use serde::{Deserialize, Serialize};

/// Desired task position, velocity and acceleration at one instant (planar, m = 2).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct TaskPoint {
    /// p_d, m.
    pub p: [f64; 2],
    /// ṗ_d, m/s.
    pub v: [f64; 2],
    /// p̈_d, m/s².
    pub a: [f64; 2],
}

/// Quintic time scaling σ(τ) = 10τ³ − 15τ⁴ + 6τ⁵ on τ ∈ [0, 1] with its first two derivatives
/// (zero velocity and acceleration at both ends); constant outside [0, 1].
pub fn quintic(tau: f64) -> (f64, f64, f64) {
    if tau <= 0.0 {
        (0.0, 0.0, 0.0)
    } else if tau >= 1.0 {
        (1.0, 0.0, 0.0)
    } else {
        let t2 = tau * tau;
        let t3 = t2 * tau;
        (
            t3 * (10.0 - 15.0 * tau + 6.0 * t2),
            30.0 * t2 * (1.0 - 2.0 * tau + t2),
            60.0 * tau * (1.0 - 3.0 * tau + 2.0 * t2),
        )
    }
}

/// A desired task-space path with its timing.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "type", rename_all = "kebab-case", deny_unknown_fields)]
pub enum Trajectory {
    /// A circle traced `turns` times in `duration` seconds, counter-clockwise for positive
    /// `turns`, starting at angle `start_angle` (rad, from +x); the arc length follows a quintic
    /// in time, so the path starts and ends at rest. After `duration` the point holds still.
    Circle {
        /// Centre, m.
        center: [f64; 2],
        /// Radius, m (> 0).
        radius: f64,
        /// Number of revolutions (negative: clockwise).
        turns: f64,
        /// Angle of the start point on the circle, rad.
        #[serde(default)]
        start_angle: f64,
        /// Time to trace it, s (> 0).
        duration: f64,
    },
    /// A fixed point.
    Hold {
        /// The point, m.
        point: [f64; 2],
    },
}

impl Trajectory {
    /// p_d, ṗ_d, p̈_d at time `t` (s).
    pub fn sample(&self, t: f64) -> TaskPoint {
        match *self {
            Trajectory::Circle {
                center,
                radius,
                turns,
                start_angle,
                duration,
            } => {
                let total = turns * std::f64::consts::TAU;
                let (s, sd, sdd) = quintic(t / duration);
                let phi = start_angle + total * s;
                let phid = total * sd / duration;
                let phidd = total * sdd / (duration * duration);
                let (sn, cs) = phi.sin_cos();
                TaskPoint {
                    p: [center[0] + radius * cs, center[1] + radius * sn],
                    v: [-radius * sn * phid, radius * cs * phid],
                    a: [
                        -radius * (sn * phidd + cs * phid * phid),
                        radius * (cs * phidd - sn * phid * phid),
                    ],
                }
            }
            Trajectory::Hold { point } => TaskPoint {
                p: point,
                ..TaskPoint::default()
            },
        }
    }

    /// Checks the parameters; the message names the offending field.
    pub fn validate(&self) -> Result<(), String> {
        match *self {
            Trajectory::Circle {
                center,
                radius,
                turns,
                start_angle,
                duration,
            } => {
                if !(radius.is_finite() && radius > 0.0) {
                    return Err(format!("task.radius = {radius}: must be finite and > 0"));
                }
                if !(duration.is_finite() && duration > 0.0) {
                    return Err(format!(
                        "task.duration = {duration}: must be finite and > 0"
                    ));
                }
                if !(turns.is_finite()
                    && start_angle.is_finite()
                    && center.iter().all(|c| c.is_finite()))
                {
                    return Err(
                        "task.center, task.turns and task.start_angle must be finite".into(),
                    );
                }
                Ok(())
            }
            Trajectory::Hold { point } => {
                if point.iter().all(|c| c.is_finite()) {
                    Ok(())
                } else {
                    Err("task.point must be finite".into())
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn circle() -> Trajectory {
        Trajectory::Circle {
            center: [0.35, 0.0],
            radius: 0.15,
            turns: 2.0,
            start_angle: 0.0,
            duration: 2.0,
        }
    }

    #[test]
    fn starts_and_ends_at_rest_on_the_circle() {
        let c = circle();
        for t in [0.0, 2.0, 2.5] {
            let s = c.sample(t);
            assert!(
                (s.p[0] - 0.5).abs() < 1e-12 && s.p[1].abs() < 1e-12,
                "{t}: {s:?}"
            );
            assert!(s.v.iter().chain(&s.a).all(|x| x.abs() < 1e-12));
        }
        let s = c.sample(0.7);
        let r = ((s.p[0] - 0.35).powi(2) + s.p[1].powi(2)).sqrt();
        assert!((r - 0.15).abs() < 1e-14);
        // Counter-clockwise: angular momentum of the point about the centre is positive.
        assert!((s.p[0] - 0.35) * s.v[1] - s.p[1] * s.v[0] > 0.0);
    }

    #[test]
    fn velocity_and_acceleration_match_finite_differences() {
        let c = circle();
        let h = 1e-6;
        for &t in &[0.1, 0.5, 1.0, 1.37, 1.9] {
            let (a, b, s) = (c.sample(t - h), c.sample(t + h), c.sample(t));
            for i in 0..2 {
                let v_fd = (b.p[i] - a.p[i]) / (2.0 * h);
                let a_fd = (b.v[i] - a.v[i]) / (2.0 * h);
                assert!((v_fd - s.v[i]).abs() < 1e-6, "v {t} {i}");
                assert!((a_fd - s.a[i]).abs() < 1e-5, "a {t} {i}");
            }
        }
    }

    #[test]
    fn path_length_is_two_perimeters() {
        let c = circle();
        let n = 200_000;
        let dt = 2.0 / n as f64;
        let mut len = 0.0;
        for k in 0..n {
            let v = c.sample((k as f64 + 0.5) * dt).v;
            len += (v[0] * v[0] + v[1] * v[1]).sqrt() * dt;
        }
        let expect = 2.0 * std::f64::consts::TAU * 0.15;
        assert!((len - expect).abs() < 1e-6, "{len} vs {expect}");
    }
}
