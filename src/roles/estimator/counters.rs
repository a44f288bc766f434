//! The tallies of a run, kept by the estimator's loop (a leaf: saved in
//! every checkpoint, written into the report once at the end).

use serde::{Deserialize, Serialize};

/// The tallies of a run so far: kept by the loop (and the cores it
/// drives) while it runs, saved in every checkpoint so a resumed
/// estimator continues them, written into the report once at the end
/// ([`super::EstimatorReport::take_counters`]). Nothing the estimator decides on.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Counters {
    pub samples: u64,
    pub lost_samples: u64,
    pub out_of_order: u64,
    pub off_schedule_pairs: u64,
    /// States whose previous input missed its deadline and was the
    /// plant's own fallback under a gain (`STATE_FLAG_FALLBACK_INPUT`).
    #[serde(default)]
    pub fallback_pairs: u64,
    /// Of those, the pairs fed to the fit (the others came before
    /// exploration, after the commit, or were left out like any pair).
    #[serde(default)]
    pub fallback_fitted: u64,
    pub rejected_states: u64,
    pub plant_silences: u64,
    pub plant_restarts: u64,
    pub checkpoints_written: u64,
    pub schedule_start: u64,
    pub switch_step: Option<u64>,
    /// The final gain's scheduled step, once decided.
    pub learned_scheduled_step: Option<u64>,
    pub last_sample_ns: Option<u64>,
    pub last_sample_seen_ns: Option<u64>,
    pub learned_published_ns: Option<u64>,
    pub fit_ns: Option<u64>,
    /// Largest state norm seen under exploration and recovery gains.
    pub peak: f64,
    /// The plant ended the run itself: why (its terminated STOP state).
    #[serde(default)]
    pub terminated: Option<String>,
    /// States seen before the first exploration gain applied, and the sum
    /// of their squared norms: the plant's own level before anyone
    /// explored, the verdict's reference ([`crate::settle::verdict`]).
    #[serde(default)]
    pub pre_exploration_states: u64,
    /// A state produced under an exploration gain was seen (the
    /// pre-exploration tally is closed).
    #[serde(default)]
    pub explored: bool,
    #[serde(default)]
    pub pre_exploration_sum_sq: f64,
}

impl Counters {
    /// The RMS of `||x||` before exploration, if any state was seen then.
    pub fn pre_exploration_rms(&self) -> Option<f64> {
        (self.pre_exploration_states > 0)
            .then(|| (self.pre_exploration_sum_sq / self.pre_exploration_states as f64).sqrt())
    }
}
