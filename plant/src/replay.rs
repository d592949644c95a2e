//! Open-loop replay: the states a run recorded in its `log.csv`, fed to a controller over any
//! [`PlantLink`] with no dynamics, and the commands it answers with collected. The handshake,
//! the tokens and the classification of every command are those of a real run, so a
//! controller cannot tell a replay from a plant until it compares what follows its command.
//!
//! Exact to the bit: the log writes every f64 so that it reads back to the same bits (see
//! [`crate::output::csv_log`]), so the states replayed are the states the controller saw.

use std::time::Instant;

use cosim_common::msg::{Header, JointCommand, MsgKind, PlantState, MAX_DOF};
use cosim_common::transport::PlantLink;

use crate::output::{LogTable, Recorder, StepRecord};
use crate::session::{PlantSpec, Received, Session};
use crate::PlantError;

/// One recorded step: what the plant sent, and the torque the controller answered with.
#[derive(Debug, Clone, PartialEq)]
pub struct RecordedStep {
    /// Control step k.
    pub step: u64,
    /// q(t_k), rad.
    pub q: Vec<f64>,
    /// q̇(t_k), rad/s.
    pub qd: Vec<f64>,
    /// The torque applied over the step before (0 at step 0), N·m.
    pub tau_applied: Vec<f64>,
    /// The commanded torque the controller answered with (`tau_cmd` columns), N·m.
    pub tau_cmd: Vec<f64>,
}

/// The steps of a log of a model with `n` joints. Refused, naming the reason, unless it holds
/// every step from 0 on (`output.log_every = 1`) with the columns q, qd, tau, tau_cmd.
pub fn recorded_steps(log: &LogTable, n: usize) -> Result<Vec<RecordedStep>, String> {
    let col = |name: String| {
        log.column(&name)
            .ok_or_else(|| format!("the log has no column {name}"))
    };
    let cols = |prefix: &str| -> Result<Vec<usize>, String> {
        (1..=n).map(|j| col(format!("{prefix}{j}"))).collect()
    };
    let (step, q, qd, tau, cmd) = (
        col("step".into())?,
        cols("q")?,
        cols("qd")?,
        cols("tau")?,
        cols("tau_cmd")?,
    );
    let pick = |row: &[f64], c: &[usize]| c.iter().map(|&i| row[i]).collect::<Vec<f64>>();
    let mut out: Vec<RecordedStep> = Vec::with_capacity(log.rows.len());
    for (k, row) in log.rows.iter().enumerate() {
        if row.len() < log.columns.len() {
            return Err(format!("row {} has {} cells", k + 1, row.len()));
        }
        if row[step] != k as f64 {
            return Err(format!(
                "row {} is step {} (expected {k}): replay needs every step from 0 on \
                 (output.log_every = 1)",
                k + 1,
                row[step]
            ));
        }
        let tau_applied = match out.last() {
            None => vec![0.0; n],
            Some(_) => pick(&log.rows[k - 1], &tau),
        };
        out.push(RecordedStep {
            step: k as u64,
            q: pick(row, &q),
            qd: pick(row, &qd),
            tau_applied,
            tau_cmd: pick(row, &cmd),
        });
    }
    if out.is_empty() {
        return Err("the log has no rows".into());
    }
    Ok(out)
}

/// Discards records and events: a replay writes no outputs of a run.
struct Discard;

impl Recorder for Discard {
    fn record(&mut self, _rec: &StepRecord, _write_row: bool) -> std::io::Result<()> {
        Ok(())
    }
}

/// Plays the plant's part with `steps` instead of dynamics: handshake, then each recorded
/// state sent and its command awaited (within `spec`'s timeouts), then `End`. Returns the
/// commands, one per step. A command the plant would reject ends the replay with the reason.
pub fn replay(
    spec: &PlantSpec,
    link: &mut dyn PlantLink,
    steps: &[RecordedStep],
) -> Result<Vec<JointCommand>, PlantError> {
    let mut s = Session::new(spec)?;
    let mut rec = Discard;
    s.handshake(link, Instant::now() + spec.connect_timeout, &mut rec)?;
    let n = s.n.min(MAX_DOF);
    let mut commands = Vec::with_capacity(steps.len());
    let result = (|| {
        for st in steps {
            let k = st.step;
            let mut state = PlantState::zeroed(Header::with(&s.hello, MsgKind::Step, k));
            state.q[..n].copy_from_slice(&st.q[..n]);
            state.qd[..n].copy_from_slice(&st.qd[..n]);
            state.tau_applied[..n].copy_from_slice(&st.tau_applied[..n]);
            link.send_state(&state)
                .map_err(|e| PlantError::from_link(k, e))?;
            match s.receive(link, k, Instant::now() + spec.step_timeout, &mut rec)? {
                Received::Command(cmd) => commands.push(cmd),
                Received::Rejected(detail) => {
                    return Err(PlantError::BadCommand {
                        step: k,
                        reason: detail,
                    })
                }
                Received::Aborted(step, reason) => {
                    return Err(PlantError::ControllerAborted { step, reason })
                }
                Received::Link(e) => return Err(PlantError::from_link(k, e)),
            }
        }
        Ok(())
    })();
    let failure = result.as_ref().err().map(|e| format!("replay: {e}"));
    s.close(link, failure.as_deref(), true);
    result.map(|()| commands)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn table(rows: &[[f64; 9]]) -> LogTable {
        LogTable {
            columns: [
                "step", "t", "q1", "q2", "qd1", "qd2", "tau_cmd1", "tau1", "tau2",
            ]
            .iter()
            .map(|s| s.to_string())
            .chain(["tau_cmd2".to_string()])
            .collect(),
            rows: rows
                .iter()
                .map(|r| r.iter().copied().chain([r[6] * 2.0]).collect())
                .collect(),
        }
    }

    #[test]
    fn a_log_gives_the_states_sent_and_the_commands_answered() {
        let t = table(&[
            [0.0, 0.0, 1.0, 2.0, 0.1, 0.2, 5.0, 4.0, 3.0],
            [1.0, 0.001, 1.1, 2.1, 0.3, 0.4, 6.0, 4.5, 3.5],
        ]);
        let s = recorded_steps(&t, 2).unwrap();
        assert_eq!(s.len(), 2);
        assert_eq!(s[1].q, vec![1.1, 2.1]);
        assert_eq!(s[1].qd, vec![0.3, 0.4]);
        // The torque applied before step 1 is the one logged at step 0.
        assert_eq!(s[0].tau_applied, vec![0.0, 0.0]);
        assert_eq!(s[1].tau_applied, vec![4.0, 3.0]);
        assert_eq!(s[1].tau_cmd, vec![6.0, 12.0]);
    }

    #[test]
    fn a_log_with_steps_left_out_or_columns_missing_is_refused() {
        let t = table(&[
            [0.0, 0.0, 1.0, 2.0, 0.1, 0.2, 5.0, 4.0, 3.0],
            [2.0, 0.002, 1.1, 2.1, 0.3, 0.4, 6.0, 4.5, 3.5],
        ]);
        assert!(recorded_steps(&t, 2).unwrap_err().contains("log_every"));
        assert!(recorded_steps(&t, 3).unwrap_err().contains("no column q3"));
    }
}
