//! How a process or a run ended: one typed [`Outcome`] with its exit code,
//! and the rule that merges the three processes' outcomes into the run's
//! ([`run_outcome`]). In JSON reports an outcome is its snake_case name
//! (`"finished"`, `"fit_failed"`, ...).

use serde::{Deserialize, Serialize};

/// How a process or a run ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Outcome {
    /// The run ended as planned (the controller's FINAL input, the plant's
    /// STOP state, or `--max-steps`).
    Finished,
    /// A SIGTERM/SIGINT asked the process to stop.
    Stopped,
    /// The launcher was interrupted (Ctrl-C).
    Interrupted,
    /// The launcher gave up after `--timeout`.
    Timeout,
    /// A safety bound stopped the run (state or input norm, or non-finite).
    Diverged,
    /// The estimator could not learn a gain from the data.
    FitFailed,
    /// The plant went silent and did not return within `plant_timeout_s`.
    PlantLost,
    /// The plant ended the run itself (a terminated STOP state: it fell,
    /// or left its limits). Never `stabilized`.
    PlantTerminated,
    /// A process failed (its log says why) or wrote no report.
    #[default]
    Error,
}

/// Every outcome, for documentation and tests.
pub const ALL: [Outcome; 9] = [
    Outcome::Finished,
    Outcome::Stopped,
    Outcome::Interrupted,
    Outcome::Timeout,
    Outcome::Diverged,
    Outcome::FitFailed,
    Outcome::PlantLost,
    Outcome::PlantTerminated,
    Outcome::Error,
];

impl Outcome {
    /// The name used in reports and logs.
    pub fn name(self) -> &'static str {
        match self {
            Outcome::Finished => "finished",
            Outcome::Stopped => "stopped",
            Outcome::Interrupted => "interrupted",
            Outcome::Timeout => "timeout",
            Outcome::Diverged => "diverged",
            Outcome::FitFailed => "fit_failed",
            Outcome::PlantLost => "plant_lost",
            Outcome::PlantTerminated => "plant_terminated",
            Outcome::Error => "error",
        }
    }

    /// The exit code of a process or `stabilizer run` that ended this way:
    /// 0 finished or stopped, 1 error, 2 diverged, 3 fit failed, 4 plant
    /// lost, 5 timeout, 6 plant terminated, 130 interrupted (as a shell reports Ctrl-C).
    /// (`stabilizer run` also exits 2, before starting anything, when its
    /// configuration is invalid; clap does the same for a bad command line.)
    pub fn exit_code(self) -> i32 {
        match self {
            Outcome::Finished | Outcome::Stopped => 0,
            Outcome::Error => 1,
            Outcome::Diverged => 2,
            Outcome::FitFailed => 3,
            Outcome::PlantLost => 4,
            Outcome::Timeout => 5,
            Outcome::PlantTerminated => 6,
            Outcome::Interrupted => 130,
        }
    }

    /// Parses a report's name; `None` for anything else.
    pub fn from_name(name: &str) -> Option<Outcome> {
        ALL.into_iter().find(|o| o.name() == name)
    }
}

impl std::fmt::Display for Outcome {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// How one child process of a run ended, as the launcher saw it.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct ProcessEnd {
    /// The outcome in its report (`None`: no readable report).
    pub outcome: Option<Outcome>,
    /// Its exit code (`None`: killed by a signal, or not started).
    pub exit_code: Option<i32>,
}

impl ProcessEnd {
    fn is(&self, o: Outcome) -> bool {
        self.outcome == Some(o)
    }

    fn clean(&self) -> bool {
        self.exit_code == Some(0)
    }
}

/// The ends of a run's processes. `plant` is `None` for an external plant.
#[derive(Debug, Clone, Copy, Default)]
pub struct RunEnds {
    pub launcher: Option<Outcome>,
    pub plant: Option<ProcessEnd>,
    pub controller: ProcessEnd,
    pub estimator: ProcessEnd,
}

/// The run's outcome, in order of precedence:
/// 1. the launcher's own (`interrupted`, `timeout`);
/// 2. `diverged` if any process stopped at a safety bound;
///    `plant_terminated` if the plant ended the run itself (any process
///    saw its terminated STOP state);
/// 3. `plant_lost` if the controller or estimator lost the plant;
/// 4. `fit_failed` if the estimator could not learn;
/// 5. `finished` if the controller and estimator exited 0 and the built-in
///    plant finished and exited 0 (with an external plant: the estimator
///    finished);
/// 6. otherwise `error`.
pub fn run_outcome(ends: &RunEnds) -> Outcome {
    if let Some(o) = ends.launcher {
        return o;
    }
    let all = [
        ends.plant.unwrap_or_default(),
        ends.controller,
        ends.estimator,
    ];
    if all.iter().any(|e| e.is(Outcome::Diverged)) {
        return Outcome::Diverged;
    }
    if all.iter().any(|e| e.is(Outcome::PlantTerminated)) {
        return Outcome::PlantTerminated;
    }
    if ends.controller.is(Outcome::PlantLost) || ends.estimator.is(Outcome::PlantLost) {
        return Outcome::PlantLost;
    }
    if ends.estimator.is(Outcome::FitFailed) {
        return Outcome::FitFailed;
    }
    let service_clean = ends.controller.clean() && ends.estimator.clean();
    let plant_finished = match ends.plant {
        Some(p) => p.is(Outcome::Finished) && p.clean(),
        None => ends.estimator.is(Outcome::Finished),
    };
    if service_clean && plant_finished {
        Outcome::Finished
    } else {
        Outcome::Error
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn end(o: Outcome, code: i32) -> ProcessEnd {
        ProcessEnd {
            outcome: Some(o),
            exit_code: Some(code),
        }
    }

    #[test]
    fn names_round_trip_through_json_and_parsing() {
        for o in ALL {
            assert_eq!(Outcome::from_name(o.name()), Some(o));
            let json = serde_json::to_string(&o).unwrap();
            assert_eq!(json, format!("\"{}\"", o.name()));
            assert_eq!(serde_json::from_str::<Outcome>(&json).unwrap(), o);
        }
        assert_eq!(Outcome::from_name("finishd"), None);
    }

    #[test]
    fn exit_codes_are_distinct_except_for_the_two_clean_ends() {
        let mut codes: Vec<i32> = ALL
            .iter()
            .filter(|o| **o != Outcome::Stopped)
            .map(|o| o.exit_code())
            .collect();
        codes.sort();
        codes.dedup();
        assert_eq!(codes.len(), ALL.len() - 1);
        assert_eq!(Outcome::Stopped.exit_code(), 0);
    }

    #[test]
    fn a_clean_run_finishes() {
        let ends = RunEnds {
            launcher: None,
            plant: Some(end(Outcome::Finished, 0)),
            controller: end(Outcome::Finished, 0),
            estimator: end(Outcome::Finished, 0),
        };
        assert_eq!(run_outcome(&ends), Outcome::Finished);
        // An external plant: the estimator's word decides.
        let external = RunEnds {
            plant: None,
            ..ends
        };
        assert_eq!(run_outcome(&external), Outcome::Finished);
    }

    #[test]
    fn precedence_launcher_then_diverged_then_lost_then_fit_failed() {
        let base = RunEnds {
            launcher: None,
            plant: Some(end(Outcome::Diverged, 2)),
            controller: end(Outcome::PlantLost, 4),
            estimator: end(Outcome::FitFailed, 3),
        };
        assert_eq!(run_outcome(&base), Outcome::Diverged);
        let interrupted = RunEnds {
            launcher: Some(Outcome::Interrupted),
            ..base
        };
        assert_eq!(run_outcome(&interrupted), Outcome::Interrupted);
        let lost = RunEnds {
            plant: Some(end(Outcome::Stopped, 0)),
            ..base
        };
        assert_eq!(run_outcome(&lost), Outcome::PlantLost);
        let failed = RunEnds {
            controller: end(Outcome::Finished, 0),
            ..lost
        };
        assert_eq!(run_outcome(&failed), Outcome::FitFailed);
        // A plant that ended the run itself: before lost and fit failed,
        // after diverged.
        let terminated = RunEnds {
            estimator: end(Outcome::PlantTerminated, 6),
            ..lost
        };
        assert_eq!(run_outcome(&terminated), Outcome::PlantTerminated);
        let terminated_and_diverged = RunEnds {
            estimator: end(Outcome::PlantTerminated, 6),
            ..base
        };
        assert_eq!(run_outcome(&terminated_and_diverged), Outcome::Diverged);
    }

    #[test]
    fn a_crashed_or_silent_process_is_an_error() {
        let crashed = RunEnds {
            launcher: None,
            plant: Some(end(Outcome::Finished, 0)),
            controller: ProcessEnd {
                outcome: None,
                exit_code: None,
            },
            estimator: end(Outcome::Finished, 0),
        };
        assert_eq!(run_outcome(&crashed), Outcome::Error);
        let plant_failed = RunEnds {
            plant: Some(end(Outcome::Finished, 1)),
            controller: end(Outcome::Finished, 0),
            ..crashed
        };
        assert_eq!(run_outcome(&plant_failed), Outcome::Error);
    }
}
