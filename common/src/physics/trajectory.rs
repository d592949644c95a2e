//! Desired task trajectories in 3-D with analytic velocity and acceleration.
//!
//! (About 500 lines of code; the rest of this file are its tests, which check every shape's
//! velocity and acceleration against finite differences of its position, next to the shape.)
//!
//! A [`Trajectory`] is read from the `[task]` table of a run configuration, selected by its
//! `type` key:
//!
//! - `circle`: a circle of `radius` about `center` in the plane with normal `normal` (default
//!   +z), traced `turns` times in `duration` seconds, counter-clockwise about the normal for
//!   positive `turns`, starting at `start_angle` measured from `start_direction`;
//! - `line`: a straight line from `start` to `end` in `duration` seconds;
//! - `waypoints`: straight lines through `points`, arriving at `points[k]` at `times[k]`;
//! - `hold`: a fixed `point`.
//!
//! Every moving variant uses the quintic time scaling [`quintic`], so it starts and ends at rest
//! (zero velocity and acceleration), and it holds still outside its time span. Positions are
//! written as arrays of 2 or 3 numbers ([`Point3`]); `[x, y]` means `z = 0`.
//!
//! Planar convention: a planar robot (task dimension 2) tracks the x-y components only, so
//! [`Trajectory::validate`] with `planar = true` additionally demands that every point and centre
//! has `z = 0` and that a circle lies in the x-y plane (normal ±z). For such a trajectory `z`,
//! `ż` and `z̈` are zero, and the circle with the default normal and start direction reproduces
//! the original planar circle formula bit for bit.

use std::fmt;

use serde::de::{self, SeqAccess, Visitor};
use serde::{Deserialize, Deserializer, Serialize, Serializer};

/// Desired task position, velocity and acceleration at one instant (x, y, z).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct TaskPoint {
    /// p_d, m.
    pub p: [f64; 3],
    /// ṗ_d, m/s.
    pub v: [f64; 3],
    /// p̈_d, m/s².
    pub a: [f64; 3],
}

/// A point or direction in 3-D (x, y, z).
///
/// Deserialises from an array of 2 or 3 numbers (`[x, y]` means `z = 0`); serialises as 3
/// numbers. Non-finite values are accepted here and rejected by [`Trajectory::validate`].
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Point3(pub [f64; 3]);

impl From<[f64; 3]> for Point3 {
    fn from(p: [f64; 3]) -> Self {
        Point3(p)
    }
}

impl From<[f64; 2]> for Point3 {
    /// `[x, y]` becomes `[x, y, 0]`.
    fn from(p: [f64; 2]) -> Self {
        Point3([p[0], p[1], 0.0])
    }
}

impl fmt::Display for Point3 {
    /// Formats as `[x, y, z]`.
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "[{}, {}, {}]", self.0[0], self.0[1], self.0[2])
    }
}

impl Serialize for Point3 {
    fn serialize<S: Serializer>(&self, serializer: S) -> Result<S::Ok, S::Error> {
        self.0.serialize(serializer)
    }
}

impl<'de> Deserialize<'de> for Point3 {
    fn deserialize<D: Deserializer<'de>>(deserializer: D) -> Result<Self, D::Error> {
        struct Point3Visitor;

        impl<'de> Visitor<'de> for Point3Visitor {
            type Value = Point3;

            fn expecting(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
                f.write_str("an array of 2 or 3 numbers")
            }

            fn visit_seq<A: SeqAccess<'de>>(self, mut seq: A) -> Result<Point3, A::Error> {
                let mut p = [0.0; 3];
                let mut n = 0usize;
                while n < 3 {
                    match seq.next_element::<f64>()? {
                        Some(x) => {
                            p[n] = x;
                            n += 1;
                        }
                        None => break,
                    }
                }
                if n == 3 {
                    // Count any surplus elements for the message.
                    while seq.next_element::<de::IgnoredAny>()?.is_some() {
                        n += 1;
                    }
                }
                if n == 2 || n == 3 {
                    Ok(Point3(p))
                } else {
                    Err(de::Error::custom(format_args!(
                        "expected 2 or 3 numbers, got {n}"
                    )))
                }
            }
        }

        deserializer.deserialize_seq(Point3Visitor)
    }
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
    /// A circle p = c + r (cos φ û + sin φ v̂) in the plane through `center` with normal n̂,
    /// φ = `start_angle` + 2π·`turns`·σ(t/`duration`) with the quintic σ, so it starts and ends
    /// at rest and holds still after `duration`. Counter-clockwise about n̂ for positive `turns`.
    ///
    /// The in-plane axes are û = the normalised projection of `start_direction` onto the plane
    /// (default +x, or +y when +x is nearly parallel to n̂, |n̂·x̂| > 0.9) and v̂ = n̂ × û.
    Circle {
        /// Centre, m.
        center: Point3,
        /// Radius, m (> 0).
        radius: f64,
        /// Number of revolutions (negative: clockwise about the normal).
        turns: f64,
        /// Angle of the start point on the circle, rad, measured from û towards v̂.
        #[serde(default)]
        start_angle: f64,
        /// Time to trace it, s (> 0).
        duration: f64,
        /// Normal of the circle's plane, any non-zero length (default +z).
        #[serde(default)]
        normal: Option<Point3>,
        /// Direction of angle zero, projected onto the plane; must not be parallel to the
        /// normal (default +x, or +y when +x is nearly parallel to the normal).
        #[serde(default)]
        start_direction: Option<Point3>,
    },
    /// A straight line p = start + (end − start) σ(t/duration), at rest at both ends; holds
    /// `start` before t = 0 and `end` after `duration`.
    Line {
        /// Start point, m.
        start: Point3,
        /// End point, m.
        end: Point3,
        /// Time to travel it, s (> 0).
        duration: f64,
    },
    /// Straight segments through `points`, arriving at `points[k]` at `times[k]` with quintic
    /// timing on each segment, so the path rests at every waypoint. Holds `points[0]` before
    /// `times[0]` and the last point after the last time.
    Waypoints {
        /// The waypoints, m (at least 2).
        points: Vec<Point3>,
        /// Arrival time at each waypoint, s: as many as `points`, strictly increasing,
        /// `times[0]` ≥ 0 is the start time.
        times: Vec<f64>,
    },
    /// A fixed point.
    Hold {
        /// The point, m.
        point: Point3,
    },
}

/// Threshold on |n̂·x̂| above which the default start direction switches from +x to +y.
const NEAR_PARALLEL: f64 = 0.9;
/// Smallest accepted sin(angle) between `start_direction` and `normal`.
const MIN_SIN_ANGLE: f64 = 1e-6;

fn dot(a: [f64; 3], b: [f64; 3]) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

fn cross(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
}

/// Euclidean length, scaled so that it neither overflows nor underflows.
fn norm(a: [f64; 3]) -> f64 {
    let m = a.iter().fold(0.0_f64, |m, x| m.max(x.abs()));
    if m == 0.0 || m.is_infinite() {
        return m;
    }
    let s = scale(a, m);
    dot(s, s).sqrt() * m
}

fn scale(a: [f64; 3], s: f64) -> [f64; 3] {
    [a[0] / s, a[1] / s, a[2] / s]
}

/// `d` minus its component along the unit vector `n`.
fn project(d: [f64; 3], n: [f64; 3]) -> [f64; 3] {
    let k = dot(d, n);
    [d[0] - k * n[0], d[1] - k * n[1], d[2] - k * n[2]]
}

/// x·u + y·v for one component, leaving out a term whose axis component is exactly zero. This
/// is the same value, but it keeps the sign of a zero result, so that for û = x̂, v̂ = ŷ the
/// result is bit for bit the planar formula.
fn comb(x: f64, u: f64, y: f64, v: f64) -> f64 {
    if v == 0.0 {
        x * u
    } else if u == 0.0 {
        y * v
    } else {
        x * u + y * v
    }
}

/// Unit normal n̂ and in-plane axes û, v̂ = n̂ × û of a circle (NaN if degenerate).
fn circle_axes(
    normal: Option<Point3>,
    start_direction: Option<Point3>,
) -> ([f64; 3], [f64; 3], [f64; 3]) {
    let n = normal.map_or([0.0, 0.0, 1.0], |p| p.0);
    let n = scale(n, norm(n));
    let d = match start_direction {
        Some(d) => d.0,
        None if n[0].abs() > NEAR_PARALLEL => [0.0, 1.0, 0.0],
        None => [1.0, 0.0, 0.0],
    };
    let w = project(d, n);
    let u = scale(w, norm(w));
    (n, u, cross(n, u))
}

/// Straight move from `a` to `b` with quintic timing over `dur` seconds at local time `t`.
fn segment(a: [f64; 3], b: [f64; 3], t: f64, dur: f64) -> TaskPoint {
    let tau = t / dur;
    if tau >= 1.0 {
        return TaskPoint {
            p: b,
            ..TaskPoint::default()
        };
    }
    let (s, sd, sdd) = quintic(tau);
    let (sd, sdd) = (sd / dur, sdd / (dur * dur));
    let mut out = TaskPoint::default();
    for i in 0..3 {
        let d = b[i] - a[i];
        out.p[i] = a[i] + d * s;
        out.v[i] = d * sd;
        out.a[i] = d * sdd;
    }
    out
}

fn finite(p: Point3) -> bool {
    p.0.iter().all(|x| x.is_finite())
}

fn check_point(field: &str, p: Point3, planar: bool) -> Result<(), String> {
    if !finite(p) {
        return Err(format!("{field} = {p}: must be finite"));
    }
    if planar && p.0[2] != 0.0 {
        return Err(format!("{field} = {p}: a planar task needs z = 0"));
    }
    Ok(())
}

fn check_positive(field: &str, x: f64) -> Result<(), String> {
    if x.is_finite() && x > 0.0 {
        Ok(())
    } else {
        Err(format!("{field} = {x}: must be finite and > 0"))
    }
}

fn check_finite(field: &str, x: f64) -> Result<(), String> {
    if x.is_finite() {
        Ok(())
    } else {
        Err(format!("{field} = {x}: must be finite"))
    }
}

impl Trajectory {
    /// p_d, ṗ_d, p̈_d at time `t` (s). Does not allocate. The result is meaningful only for a
    /// trajectory that passes [`Trajectory::validate`]; an invalid one may give NaN.
    pub fn sample(&self, t: f64) -> TaskPoint {
        match self {
            &Trajectory::Circle {
                center,
                radius,
                turns,
                start_angle,
                duration,
                normal,
                start_direction,
            } => {
                let (_, u, w) = circle_axes(normal, start_direction);
                let c = center.0;
                let total = turns * std::f64::consts::TAU;
                let (s, sd, sdd) = quintic(t / duration);
                let phi = start_angle + total * s;
                let phid = total * sd / duration;
                let phidd = total * sdd / (duration * duration);
                let (sn, cs) = phi.sin_cos();
                // In-plane coordinates along (û, v̂), exactly the planar formula.
                let (px, py) = (radius * cs, radius * sn);
                let (vx, vy) = (-radius * sn * phid, radius * cs * phid);
                let (ax, ay) = (
                    -radius * (sn * phidd + cs * phid * phid),
                    radius * (cs * phidd - sn * phid * phid),
                );
                let mut out = TaskPoint::default();
                for i in 0..3 {
                    out.p[i] = c[i] + comb(px, u[i], py, w[i]);
                    out.v[i] = comb(vx, u[i], vy, w[i]);
                    out.a[i] = comb(ax, u[i], ay, w[i]);
                }
                out
            }
            &Trajectory::Line {
                start,
                end,
                duration,
            } => segment(start.0, end.0, t, duration),
            Trajectory::Waypoints { points, times } => {
                let n = points.len().min(times.len());
                if n == 0 {
                    return TaskPoint {
                        p: [f64::NAN; 3],
                        v: [f64::NAN; 3],
                        a: [f64::NAN; 3],
                    };
                }
                let hold = |p: Point3| TaskPoint {
                    p: p.0,
                    ..TaskPoint::default()
                };
                if t < times[0] || n == 1 {
                    return hold(points[0]);
                }
                if t >= times[n - 1] {
                    return hold(points[n - 1]);
                }
                // times[k] <= t < times[k + 1].
                let k = times[..n]
                    .partition_point(|&tk| tk <= t)
                    .saturating_sub(1)
                    .min(n - 2);
                segment(
                    points[k].0,
                    points[k + 1].0,
                    t - times[k],
                    times[k + 1] - times[k],
                )
            }
            &Trajectory::Hold { point } => TaskPoint {
                p: point.0,
                ..TaskPoint::default()
            },
        }
    }

    /// The start point, `sample(0).p`.
    pub fn start(&self) -> [f64; 3] {
        self.sample(0.0).p
    }

    /// Time (s) after which the trajectory holds still: `duration` for a circle or line, the
    /// last waypoint time, 0 for a hold.
    pub fn end_time(&self) -> f64 {
        match self {
            Trajectory::Circle { duration, .. } | Trajectory::Line { duration, .. } => *duration,
            Trajectory::Waypoints { times, .. } => times.last().copied().unwrap_or(0.0),
            Trajectory::Hold { .. } => 0.0,
        }
    }

    /// Checks the parameters; the message names the offending field (`task.<field>`).
    ///
    /// All numbers must be finite; radius and durations > 0; the circle normal non-zero and the
    /// start direction not parallel to it; waypoints need at least 2 points, one time per point,
    /// strictly increasing from `times[0]` ≥ 0. With `planar`, every point and centre must have
    /// z = 0 and a circle normal must be ±z.
    pub fn validate(&self, planar: bool) -> Result<(), String> {
        match self {
            &Trajectory::Circle {
                center,
                radius,
                turns,
                start_angle,
                duration,
                normal,
                start_direction,
            } => {
                check_point("task.center", center, planar)?;
                check_positive("task.radius", radius)?;
                check_finite("task.turns", turns)?;
                check_finite("task.start_angle", start_angle)?;
                check_positive("task.duration", duration)?;
                if let Some(nv) = normal {
                    if !finite(nv) {
                        return Err(format!("task.normal = {nv}: must be finite"));
                    }
                    if norm(nv.0) == 0.0 {
                        return Err(format!("task.normal = {nv}: must be non-zero"));
                    }
                    if planar && (nv.0[0] != 0.0 || nv.0[1] != 0.0) {
                        return Err(format!(
                            "task.normal = {nv}: a planar task needs the circle in the x-y \
                             plane (normal ±z)"
                        ));
                    }
                }
                if let Some(d) = start_direction {
                    if !finite(d) {
                        return Err(format!("task.start_direction = {d}: must be finite"));
                    }
                    let len = norm(d.0);
                    if len == 0.0 {
                        return Err(format!("task.start_direction = {d}: must be non-zero"));
                    }
                    let (n, _, _) = circle_axes(normal, None);
                    if norm(project(d.0, n)) <= MIN_SIN_ANGLE * len {
                        return Err(format!(
                            "task.start_direction = {d}: must not be parallel to task.normal"
                        ));
                    }
                }
                Ok(())
            }
            &Trajectory::Line {
                start,
                end,
                duration,
            } => {
                check_point("task.start", start, planar)?;
                check_point("task.end", end, planar)?;
                check_positive("task.duration", duration)
            }
            Trajectory::Waypoints { points, times } => {
                if points.len() < 2 {
                    return Err(format!(
                        "task.points: needs at least 2 waypoints, got {}",
                        points.len()
                    ));
                }
                if times.len() != points.len() {
                    return Err(format!(
                        "task.times: has {} entries but task.points has {}",
                        times.len(),
                        points.len()
                    ));
                }
                for (k, &p) in points.iter().enumerate() {
                    check_point(&format!("task.points[{k}]"), p, planar)?;
                }
                for (k, &tk) in times.iter().enumerate() {
                    check_finite(&format!("task.times[{k}]"), tk)?;
                }
                if times[0] < 0.0 {
                    return Err(format!("task.times[0] = {}: must be ≥ 0", times[0]));
                }
                for k in 1..times.len() {
                    if times[k] <= times[k - 1] {
                        return Err(format!(
                            "task.times[{k}] = {}: must be greater than task.times[{}] = {}",
                            times[k],
                            k - 1,
                            times[k - 1]
                        ));
                    }
                }
                Ok(())
            }
            &Trajectory::Hold { point } => check_point("task.point", point, planar),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::f64::consts::TAU;

    fn circle() -> Trajectory {
        Trajectory::Circle {
            center: Point3([0.35, 0.0, 0.0]),
            radius: 0.15,
            turns: 2.0,
            start_angle: 0.0,
            duration: 2.0,
            normal: None,
            start_direction: None,
        }
    }

    fn tilted() -> Trajectory {
        let k = 1.0 / 3f64.sqrt();
        Trajectory::Circle {
            center: Point3([0.3, -0.1, 0.2]),
            radius: 0.12,
            turns: 1.5,
            start_angle: 0.4,
            duration: 1.7,
            normal: Some(Point3([k, k, k])),
            start_direction: Some(Point3([0.0, 0.0, 1.0])),
        }
    }

    fn line() -> Trajectory {
        Trajectory::Line {
            start: Point3([0.1, 0.2, 0.3]),
            end: Point3([0.4, -0.2, 0.5]),
            duration: 1.5,
        }
    }

    fn waypoints() -> Trajectory {
        Trajectory::Waypoints {
            points: vec![
                Point3([0.3, 0.0, 0.0]),
                Point3([0.4, 0.1, 0.0]),
                Point3([0.4, 0.1, 0.2]),
                Point3([0.2, -0.1, 0.1]),
            ],
            times: vec![0.5, 1.0, 2.2, 3.0],
        }
    }

    fn hold() -> Trajectory {
        Trajectory::Hold {
            point: Point3([0.5, 0.1, -0.2]),
        }
    }

    fn sub(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
        [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
    }

    /// The planar circle exactly as it was computed before the 3-D rewrite.
    fn old_circle(
        center: [f64; 2],
        radius: f64,
        turns: f64,
        start_angle: f64,
        duration: f64,
        t: f64,
    ) -> ([f64; 2], [f64; 2], [f64; 2]) {
        let total = turns * std::f64::consts::TAU;
        let (s, sd, sdd) = quintic(t / duration);
        let phi = start_angle + total * s;
        let phid = total * sd / duration;
        let phidd = total * sdd / (duration * duration);
        let (sn, cs) = phi.sin_cos();
        (
            [center[0] + radius * cs, center[1] + radius * sn],
            [-radius * sn * phid, radius * cs * phid],
            [
                -radius * (sn * phidd + cs * phid * phid),
                radius * (cs * phidd - sn * phid * phid),
            ],
        )
    }

    fn assert_fd(tr: &Trajectory, ts: &[f64]) {
        // Small h: at a waypoint the jerk jumps, so the central difference of v is off there by
        // about jerk·h/4.
        let h = 1e-7;
        for &t in ts {
            let (a, b, s) = (tr.sample(t - h), tr.sample(t + h), tr.sample(t));
            for i in 0..3 {
                let v_fd = (b.p[i] - a.p[i]) / (2.0 * h);
                let a_fd = (b.v[i] - a.v[i]) / (2.0 * h);
                assert!((v_fd - s.v[i]).abs() < 1e-6, "{tr:?}: v t={t} i={i}");
                assert!((a_fd - s.a[i]).abs() < 1e-5, "{tr:?}: a t={t} i={i}");
            }
        }
    }

    fn grid(t0: f64, t1: f64, n: usize) -> Vec<f64> {
        (0..=n)
            .map(|k| t0 + (t1 - t0) * k as f64 / n as f64)
            .collect()
    }

    #[test]
    fn planar_circle_is_bit_identical_to_the_old_formula() {
        let params = [
            ([0.35, 0.0], 0.15, 2.0, 0.0, 2.0),
            ([-0.2, 0.45], 0.07, -1.25, 0.9, 3.3),
            ([0.0, -0.0], 1.0, 0.5, -2.0, 0.25),
        ];
        let mut ts = grid(-0.5, 4.0, 4507);
        ts.extend([0.0, -0.0, 0.25, 2.0, 3.3, 1e-300, f64::EPSILON]);
        for (c, r, turns, sa, dur) in params {
            for (normal, dir) in [
                (None, None),
                (Some(Point3([0.0, 0.0, 1.0])), None),
                (Some(Point3([0.0, 0.0, 4.0])), Some(Point3([2.0, 0.0, 0.0]))),
                (None, Some(Point3([1.0, 0.0, 0.7]))),
            ] {
                let tr = Trajectory::Circle {
                    center: Point3::from(c),
                    radius: r,
                    turns,
                    start_angle: sa,
                    duration: dur,
                    normal,
                    start_direction: dir,
                };
                for &t in &ts {
                    let s = tr.sample(t);
                    let (p, v, a) = old_circle(c, r, turns, sa, dur, t);
                    for i in 0..2 {
                        assert_eq!(s.p[i].to_bits(), p[i].to_bits(), "p t={t} i={i} {tr:?}");
                        assert_eq!(s.v[i].to_bits(), v[i].to_bits(), "v t={t} i={i} {tr:?}");
                        assert_eq!(s.a[i].to_bits(), a[i].to_bits(), "a t={t} i={i} {tr:?}");
                    }
                    assert_eq!([s.p[2], s.v[2], s.a[2]], [0.0; 3], "z t={t}");
                }
            }
        }
        // The configuration text itself.
        let tr = parse(PAPER_TASK).task;
        for &t in &ts {
            let s = tr.sample(t);
            let (p, v, a) = old_circle([0.35, 0.0], 0.15, 2.0, 0.0, 2.0, t);
            for i in 0..2 {
                assert_eq!(s.p[i].to_bits(), p[i].to_bits());
                assert_eq!(s.v[i].to_bits(), v[i].to_bits());
                assert_eq!(s.a[i].to_bits(), a[i].to_bits());
            }
        }
    }

    #[test]
    fn planar_circle_starts_and_ends_at_rest() {
        let c = circle();
        for t in [-1.0, 0.0, 2.0, 2.5] {
            let s = c.sample(t);
            assert!(
                (s.p[0] - 0.5).abs() < 1e-12 && s.p[1].abs() < 1e-12 && s.p[2] == 0.0,
                "{t}: {s:?}"
            );
            assert!(s.v.iter().chain(&s.a).all(|x| x.abs() < 1e-12));
        }
    }

    #[test]
    fn velocity_and_acceleration_match_finite_differences() {
        assert_fd(&circle(), &grid(0.01, 1.99, 37));
        assert_fd(&tilted(), &grid(0.01, 1.69, 37));
        let clockwise_about_x = Trajectory::Circle {
            center: Point3([0.1, 0.2, 0.3]),
            radius: 0.2,
            turns: -1.0,
            start_angle: 0.0,
            duration: 1.0,
            normal: Some(Point3([1.0, 0.0, 0.0])),
            start_direction: None,
        };
        assert_fd(&clockwise_about_x, &grid(0.01, 0.99, 23));
        assert_fd(&line(), &grid(-0.3, 1.8, 41));
        // Includes the waypoint times 0.5, 1.0, 2.2, 3.0 and points either side of them.
        let mut ts = grid(0.0, 3.5, 70);
        ts.extend([0.5 + 1e-4, 1.0 - 1e-4, 1.0 + 1e-4, 2.2 - 1e-4, 2.2 + 1e-4]);
        assert_fd(&waypoints(), &ts);
        assert_fd(&hold(), &grid(-1.0, 1.0, 5));
    }

    #[test]
    fn tilted_circle_stays_on_the_circle_in_its_plane_counter_clockwise() {
        let Trajectory::Circle {
            center,
            normal: Some(n),
            ..
        } = tilted()
        else {
            unreachable!()
        };
        let (c, n) = (center.0, n.0);
        let tr = tilted();
        for t in grid(0.0, 2.0, 200) {
            let s = tr.sample(t);
            let d = sub(s.p, c);
            assert!((norm(d) - 0.12).abs() < 1e-14, "radius t={t}");
            assert!(dot(d, n).abs() < 1e-15, "plane t={t}");
            assert!(dot(s.v, n).abs() < 1e-13 && dot(s.a, n).abs() < 1e-12);
            if t > 0.0 && t < 1.7 {
                assert!(dot(cross(d, s.v), n) > 0.0, "counter-clockwise t={t}");
            }
        }
        // Negative turns go clockwise.
        let Trajectory::Circle {
            center,
            radius,
            start_angle,
            duration,
            normal,
            start_direction,
            ..
        } = tilted()
        else {
            unreachable!()
        };
        let cw = Trajectory::Circle {
            center,
            radius,
            turns: -0.7,
            start_angle,
            duration,
            normal,
            start_direction,
        };
        let s = cw.sample(0.6);
        assert!(dot(cross(sub(s.p, c), s.v), n) < 0.0);
    }

    #[test]
    fn circle_starts_along_the_projected_start_direction() {
        // start_angle 0: p(0) − c is r times the projection of start_direction (+z) onto the
        // plane with normal (1, 1, 1)/√3, i.e. along (−1, −1, 2)/√6.
        let Trajectory::Circle {
            center,
            radius,
            turns,
            duration,
            normal,
            start_direction,
            ..
        } = tilted()
        else {
            unreachable!()
        };
        let tr = Trajectory::Circle {
            center,
            radius,
            turns,
            start_angle: 0.0,
            duration,
            normal,
            start_direction,
        };
        let d = sub(tr.start(), center.0);
        let e = scale([-1.0, -1.0, 2.0], 6f64.sqrt());
        for i in 0..3 {
            assert!((d[i] - 0.12 * e[i]).abs() < 1e-15, "{d:?}");
        }
        // Default direction when the normal is +x: +y, and angle π/2 lies along n̂ × ŷ = +z.
        let tr = Trajectory::Circle {
            center: Point3([0.0; 3]),
            radius: 1.0,
            turns: 1.0,
            start_angle: 0.0,
            duration: 1.0,
            normal: Some(Point3([1.0, 0.0, 0.0])),
            start_direction: None,
        };
        let p = tr.start();
        assert!((p[1] - 1.0).abs() < 1e-15 && p[0].abs() < 1e-15 && p[2].abs() < 1e-15);
        let p = tr.sample(0.5).p; // Half a turn: the opposite point.
        assert!((p[1] + 1.0).abs() < 1e-12 && p[0].abs() < 1e-12 && p[2].abs() < 1e-12);
        let (_, u, v) = circle_axes(Some(Point3([1.0, 0.0, 0.0])), None);
        assert_eq!((u, v), ([0.0, 1.0, 0.0], [0.0, 0.0, 1.0]));
        // Normals of any finite, non-zero length work.
        for s in [1e-300, 1e300] {
            let (n, u, v) = circle_axes(Some(Point3([0.0, s, 0.0])), None);
            assert_eq!(
                (n, u, v),
                ([0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0])
            );
        }
    }

    #[test]
    fn path_length_is_two_perimeters() {
        for tr in [circle(), {
            let Trajectory::Circle {
                center,
                radius,
                start_angle,
                normal,
                start_direction,
                ..
            } = tilted()
            else {
                unreachable!()
            };
            Trajectory::Circle {
                center,
                radius: radius + 0.03, // 0.15
                turns: 2.0,
                start_angle,
                duration: 2.0,
                normal,
                start_direction,
            }
        }] {
            let n = 200_000;
            let dt = 2.0 / n as f64;
            let mut len = 0.0;
            for k in 0..n {
                len += norm(tr.sample((k as f64 + 0.5) * dt).v) * dt;
            }
            let expect = 2.0 * TAU * 0.15;
            assert!((len - expect).abs() < 1e-6, "{len} vs {expect}");
        }
    }

    #[test]
    fn line_goes_from_start_to_end_at_rest() {
        let tr = line();
        for t in [-1.0, 0.0] {
            let s = tr.sample(t);
            assert_eq!(s.p, [0.1, 0.2, 0.3]);
            assert_eq!((s.v, s.a), ([0.0; 3], [0.0; 3]));
        }
        for t in [1.5, 2.0, 100.0] {
            let s = tr.sample(t);
            assert_eq!(s.p, [0.4, -0.2, 0.5]);
            assert_eq!((s.v, s.a), ([0.0; 3], [0.0; 3]));
        }
        // Just inside both ends: nearly at rest.
        for t in [1e-6, 1.5 - 1e-6] {
            let s = tr.sample(t);
            assert!(s.v.iter().chain(&s.a).all(|x| x.abs() < 1e-3), "{t}: {s:?}");
        }
        // Half way: the midpoint, on the segment, moving along it.
        let s = tr.sample(0.75);
        let mid = [0.25, 0.0, 0.4];
        let d = [0.3, -0.4, 0.2];
        for i in 0..3 {
            assert!((s.p[i] - mid[i]).abs() < 1e-15);
            assert!((s.v[i] - d[i] * 1.875 / 1.5).abs() < 1e-14);
        }
        assert_eq!(tr.start(), [0.1, 0.2, 0.3]);
    }

    #[test]
    fn waypoints_pass_each_point_at_its_time_at_rest() {
        let tr = waypoints();
        let Trajectory::Waypoints { points, times } = &tr else {
            unreachable!()
        };
        for (p, &t) in points.iter().zip(times) {
            let s = tr.sample(t);
            assert_eq!(s.p, p.0, "t={t}");
            assert_eq!((s.v, s.a), ([0.0; 3], [0.0; 3]), "t={t}");
        }
        assert_eq!(tr.sample(-1.0).p, points[0].0);
        assert_eq!(tr.sample(0.0).p, points[0].0);
        assert_eq!(tr.sample(10.0).p, points[3].0);
        assert_eq!(tr.sample(10.0).v, [0.0; 3]);
        // Each segment is straight: mid-segment points lie on the chord, velocity along it.
        for k in 0..3 {
            let t = 0.5 * (times[k] + times[k + 1]);
            let s = tr.sample(t);
            let chord = sub(points[k + 1].0, points[k].0);
            let off = sub(s.p, points[k].0);
            assert!(norm(cross(off, chord)) < 1e-15, "segment {k}");
            assert!(norm(cross(s.v, chord)) < 1e-14, "segment {k}");
            assert!(dot(s.v, chord) > 0.0, "segment {k}");
            for i in 0..3 {
                let mid = 0.5 * (points[k].0[i] + points[k + 1].0[i]);
                assert!((s.p[i] - mid).abs() < 1e-15, "segment {k}");
            }
        }
    }

    #[test]
    fn hold_and_end_times() {
        let tr = hold();
        for t in [-1.0, 0.0, 3.0] {
            let s = tr.sample(t);
            assert_eq!(s.p, [0.5, 0.1, -0.2]);
            assert_eq!((s.v, s.a), ([0.0; 3], [0.0; 3]));
        }
        assert_eq!(hold().end_time(), 0.0);
        assert_eq!(circle().end_time(), 2.0);
        assert_eq!(line().end_time(), 1.5);
        assert_eq!(waypoints().end_time(), 3.0);
    }

    #[test]
    fn quintic_endpoints() {
        assert_eq!(quintic(-1.0), (0.0, 0.0, 0.0));
        assert_eq!(quintic(0.0), (0.0, 0.0, 0.0));
        assert_eq!(quintic(1.0), (1.0, 0.0, 0.0));
        assert_eq!(quintic(2.0), (1.0, 0.0, 0.0));
        let (s, sd, sdd) = quintic(0.5);
        assert!((s - 0.5).abs() < 1e-15 && (sd - 1.875).abs() < 1e-15 && sdd.abs() < 1e-15);
    }

    #[test]
    fn validate_accepts_good_trajectories() {
        for planar in [false, true] {
            assert_eq!(circle().validate(planar), Ok(()));
            assert_eq!(parse(PAPER_TASK).task.validate(planar), Ok(()));
            assert_eq!(
                Trajectory::Hold {
                    point: Point3([0.5, 0.1, 0.0])
                }
                .validate(planar),
                Ok(())
            );
        }
        let down = Trajectory::Circle {
            center: Point3([0.35, 0.0, 0.0]),
            radius: 0.15,
            turns: 1.0,
            start_angle: 0.0,
            duration: 2.0,
            normal: Some(Point3([0.0, 0.0, -2.0])),
            start_direction: Some(Point3([1.0, 1.0, 5.0])),
        };
        assert_eq!(down.validate(true), Ok(()));
        for tr in [tilted(), line(), waypoints(), hold()] {
            assert_eq!(tr.validate(false), Ok(()), "{tr:?}");
        }
    }

    /// Asserts that `tr.validate(planar)` fails with a message starting with `want`.
    fn rejects(tr: Trajectory, planar: bool, want: &str) {
        match tr.validate(planar) {
            Ok(()) => panic!("accepted {tr:?} (planar {planar}), wanted {want:?}"),
            Err(e) => assert!(e.starts_with(want), "{tr:?}: got {e:?}, wanted {want:?}"),
        }
    }

    /// The tilted circle with one field changed.
    fn tilted_with(f: impl FnOnce(&mut Trajectory)) -> Trajectory {
        let mut c = tilted();
        f(&mut c);
        c
    }

    macro_rules! tilted_with {
        ($field:ident = $value:expr) => {
            tilted_with(|c| {
                if let Trajectory::Circle { $field, .. } = c {
                    *$field = $value;
                }
            })
        };
    }

    fn planar_circle(normal: Option<[f64; 3]>, start_direction: Option<[f64; 3]>) -> Trajectory {
        Trajectory::Circle {
            center: Point3([0.35, 0.0, 0.0]),
            radius: 0.15,
            turns: 1.0,
            start_angle: 0.0,
            duration: 2.0,
            normal: normal.map(Point3),
            start_direction: start_direction.map(Point3),
        }
    }

    fn line_of(start: [f64; 3], end: [f64; 3], duration: f64) -> Trajectory {
        Trajectory::Line {
            start: Point3(start),
            end: Point3(end),
            duration,
        }
    }

    fn waypoints_of(points: &[[f64; 3]], times: &[f64]) -> Trajectory {
        Trajectory::Waypoints {
            points: points.iter().copied().map(Point3).collect(),
            times: times.to_vec(),
        }
    }

    #[test]
    fn validate_rejects_bad_circles() {
        let (inf, nan) = (f64::INFINITY, f64::NAN);
        let c = Point3([nan, 0.0, 0.0]);
        let msg = "task.center = [NaN, 0, 0]: must be finite";
        rejects(tilted_with!(center = c), false, msg);
        let msg = "task.radius = 0: must be finite and > 0";
        rejects(tilted_with!(radius = 0.0), false, msg);
        rejects(tilted_with!(radius = -0.1), false, "task.radius = -0.1");
        rejects(tilted_with!(radius = inf), false, "task.radius = inf");
        rejects(
            tilted_with!(turns = nan),
            false,
            "task.turns = NaN: must be finite",
        );
        rejects(
            tilted_with!(start_angle = inf),
            false,
            "task.start_angle = inf",
        );
        rejects(tilted_with!(duration = 0.0), false, "task.duration = 0");
        rejects(tilted_with!(duration = nan), false, "task.duration = NaN");
        let zero = Some(Point3([0.0; 3]));
        rejects(
            tilted_with!(normal = zero),
            false,
            "task.normal = [0, 0, 0]: must be non-zero",
        );
        let n = Some(Point3([0.0, inf, 1.0]));
        rejects(
            tilted_with!(normal = n),
            false,
            "task.normal = [0, inf, 1]: must be finite",
        );
        let msg = "task.start_direction = [0, 0, 0]: must be non-zero";
        rejects(tilted_with!(start_direction = zero), false, msg);
        let d = Some(Point3([nan, 0.0, 0.0]));
        let msg = "task.start_direction = [NaN, 0, 0]: must be finite";
        rejects(tilted_with!(start_direction = d), false, msg);
        let d = Some(Point3([-2.0, -2.0, -2.0]));
        let msg = "task.start_direction = [-2, -2, -2]: must not be parallel to task.normal";
        rejects(tilted_with!(start_direction = d), false, msg);
        let msg = "task.start_direction = [0, 0, 1]: must not be parallel to task.normal";
        rejects(planar_circle(None, Some([0.0, 0.0, 1.0])), false, msg);
        let msg = "task.start_direction = [0, 0, 1]: must not be parallel to task.normal";
        rejects(
            planar_circle(Some([0.0, 0.0, -3.0]), Some([0.0, 0.0, 1.0])),
            true,
            msg,
        );
        // Planar: z = 0 and normal ±z.
        let msg = "task.center = [0.3, -0.1, 0.2]: a planar task needs z = 0";
        rejects(tilted(), true, msg);
        let flat = tilted_with(|c| {
            if let Trajectory::Circle { center, .. } = c {
                center.0[2] = 0.0;
            }
        });
        assert_eq!(flat.validate(false), Ok(()));
        rejects(flat, true, "task.normal = [0.5773502691896258, ");
        let msg =
            "task.normal = [1, 0, 0]: a planar task needs the circle in the x-y plane (normal ±z)";
        rejects(planar_circle(Some([1.0, 0.0, 0.0]), None), true, msg);
        rejects(
            planar_circle(Some([0.0, 1e-9, 1.0]), None),
            true,
            "task.normal = [0, ",
        );
    }

    #[test]
    fn validate_rejects_bad_lines_waypoints_and_holds() {
        let (inf, nan) = (f64::INFINITY, f64::NAN);
        let o = [0.0; 3];
        rejects(
            line_of([inf, 0.0, 0.0], o, 1.0),
            false,
            "task.start = [inf, 0, 0]: must be",
        );
        rejects(
            line_of(o, [0.0, nan, 0.0], 1.0),
            false,
            "task.end = [0, NaN, 0]: must be",
        );
        rejects(
            line_of(o, o, -1.0),
            false,
            "task.duration = -1: must be finite and > 0",
        );
        rejects(
            line_of(o, o, 0.0),
            false,
            "task.duration = 0: must be finite and > 0",
        );
        let msg = "task.start = [0.1, 0.2, 0.3]: a planar task needs z = 0";
        rejects(line(), true, msg);
        let msg = "task.end = [0, 0, 0.1]: a planar task needs z = 0";
        rejects(line_of(o, [0.0, 0.0, 0.1], 1.0), true, msg);

        let pts = [o, [0.1, 0.0, 0.0], [0.2, 0.0, 0.0]];
        let msg = "task.points: needs at least 2 waypoints, got 1";
        rejects(waypoints_of(&[o], &[0.0]), false, msg);
        rejects(
            waypoints_of(&[], &[]),
            false,
            "task.points: needs at least 2 waypoints, got 0",
        );
        let msg = "task.times: has 2 entries but task.points has 3";
        rejects(waypoints_of(&pts, &[0.0, 1.0]), false, msg);
        let msg = "task.times: has 4 entries but task.points has 3";
        rejects(waypoints_of(&pts, &[0.0, 1.0, 2.0, 3.0]), false, msg);
        let bad = [o, [nan, 0.0, 0.0], o];
        let msg = "task.points[1] = [NaN, 0, 0]: must be finite";
        rejects(waypoints_of(&bad, &[0.0, 1.0, 2.0]), false, msg);
        let msg = "task.times[1] = inf: must be finite";
        rejects(waypoints_of(&pts, &[0.0, inf, 2.0]), false, msg);
        let msg = "task.times[0] = -0.5: must be ≥ 0";
        rejects(waypoints_of(&pts, &[-0.5, 1.0, 2.0]), false, msg);
        let msg = "task.times[2] = 1: must be greater than task.times[1] = 1";
        rejects(waypoints_of(&pts, &[0.0, 1.0, 1.0]), false, msg);
        let msg = "task.times[2] = 1: must be greater than task.times[1] = 2";
        rejects(waypoints_of(&pts, &[0.0, 2.0, 1.0]), false, msg);
        let msg = "task.points[2] = [0.4, 0.1, 0.2]: a planar task needs z = 0";
        rejects(waypoints(), true, msg);

        let nan_hold = Trajectory::Hold {
            point: Point3([0.0, nan, 0.0]),
        };
        rejects(nan_hold, false, "task.point = [0, NaN, 0]: must be finite");
        rejects(
            hold(),
            true,
            "task.point = [0.5, 0.1, -0.2]: a planar task needs z = 0",
        );
    }

    #[derive(Debug, Deserialize)]
    struct Wrapper {
        task: Trajectory,
    }

    const PAPER_TASK: &str = "
[task]
type = \"circle\"
center = [0.35, 0.0]
radius = 0.15
turns = 2.0
start_angle = 0.0
duration = 2.0
";

    fn parse(text: &str) -> Wrapper {
        toml::from_str(text).unwrap_or_else(|e| panic!("{text}: {e}"))
    }

    fn parse_err(text: &str) -> String {
        match toml::from_str::<Wrapper>(text) {
            Ok(w) => panic!("{text}: parsed as {w:?}"),
            Err(e) => e.to_string(),
        }
    }

    #[test]
    fn serde_planar_circle_config_parses() {
        assert_eq!(parse(PAPER_TASK).task, circle());
        // start_angle defaults to 0, integers are accepted as numbers.
        let w = parse(
            "[task]\ntype = \"circle\"\ncenter = [0, 1]\nradius = 1\nturns = 1\nduration = 2\n",
        );
        assert_eq!(
            w.task,
            Trajectory::Circle {
                center: Point3([0.0, 1.0, 0.0]),
                radius: 1.0,
                turns: 1.0,
                start_angle: 0.0,
                duration: 2.0,
                normal: None,
                start_direction: None,
            }
        );
    }

    #[test]
    fn serde_3d_variants_parse() {
        let w = parse(
            "[task]\ntype = \"circle\"\ncenter = [0.3, -0.1, 0.2]\nradius = 0.12\nturns = 1.5\n\
             start_angle = 0.4\nduration = 1.7\nnormal = [1, 1, 1]\nstart_direction = [0, 0, 1]\n",
        );
        let Trajectory::Circle {
            center,
            normal,
            start_direction,
            ..
        } = w.task
        else {
            panic!("{w:?}")
        };
        assert_eq!(center, Point3([0.3, -0.1, 0.2]));
        assert_eq!(normal, Some(Point3([1.0, 1.0, 1.0])));
        assert_eq!(start_direction, Some(Point3([0.0, 0.0, 1.0])));
        let w = parse(
            "[task]\ntype = \"line\"\nstart = [0.1, 0.2, 0.3]\nend = [0.4, -0.2, 0.5]\n\
             duration = 1.5\n",
        );
        assert_eq!(w.task, line());
        let w = parse(
            "[task]\ntype = \"waypoints\"\npoints = [[0.3, 0.0], [0.4, 0.1, 0], [0.4, 0.1, 0.2], \
             [0.2, -0.1, 0.1]]\ntimes = [0.5, 1.0, 2.2, 3.0]\n",
        );
        assert_eq!(w.task, waypoints());
        let w = parse("[task]\ntype = \"hold\"\npoint = [0.5, 0.1, -0.2]\n");
        assert_eq!(w.task, hold());
    }

    #[test]
    fn serde_rejects_bad_input() {
        let e = parse_err("[task]\ntype = \"hold\"\npoint = [0.5, 0.1, 0.0, 1.0]\n");
        assert!(e.contains("expected 2 or 3 numbers, got 4"), "{e}");
        let e = parse_err("[task]\ntype = \"hold\"\npoint = [0.5]\n");
        assert!(e.contains("expected 2 or 3 numbers, got 1"), "{e}");
        let e = parse_err(&PAPER_TASK.replace("[0.35, 0.0]", "[0.35, 0.0, 0.0, 0.0, 0.0]"));
        assert!(e.contains("expected 2 or 3 numbers, got 5"), "{e}");
        let e = parse_err(&PAPER_TASK.replace("[0.35, 0.0]", "0.35"));
        assert!(e.contains("an array of 2 or 3 numbers"), "{e}");
        let e = parse_err(&format!("{PAPER_TASK}colour = \"red\"\n"));
        assert!(e.contains("unknown field") && e.contains("colour"), "{e}");
        let e = parse_err("[task]\ntype = \"spiral\"\n");
        assert!(e.contains("spiral"), "{e}");
    }

    #[test]
    fn serde_round_trip_writes_three_numbers() {
        let text = toml::to_string(&Wrapper2 { task: tilted() }).unwrap();
        assert!(text.contains("center = [0.3, -0.1, 0.2]"), "{text}");
        assert_eq!(parse(&text).task, tilted());
        let text = toml::to_string(&Wrapper2 { task: circle() }).unwrap();
        assert!(text.contains("center = [0.35, 0.0, 0.0]"), "{text}");
        assert_eq!(parse(&text).task, circle());
        let text = toml::to_string(&Wrapper2 { task: waypoints() }).unwrap();
        assert_eq!(parse(&text).task, waypoints());
        assert_eq!(Point3::from([1.0, 2.0]), Point3([1.0, 2.0, 0.0]));
        assert_eq!(Point3([1.0, -0.5, 0.0]).to_string(), "[1, -0.5, 0]");
    }

    #[derive(Serialize)]
    struct Wrapper2 {
        task: Trajectory,
    }
}
