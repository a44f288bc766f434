//! `stabilizer replay RUN.csv`: feeds a recorded live run (`run --record`)
//! through the same core the live estimator ran (the bounded learner's
//! [`crate::roles::bounded::BoundedCore`], or the paper schedule's
//! [`crate::roles::paper::PaperCore`]) and reproduces its theta_hat and
//! learned gain bit for bit: one algorithm offline and live.
//!
//! The record holds, per plant step, the state x(t) as published (f64
//! printed in its shortest round-trip form), the input u(t), the id of the
//! gain that computed u(t) (0: none or a missed deadline) and whether u(t)
//! missed its deadline: exactly what the live estimator's pairs are made
//! of (`StateMsg.applied_gain_id` and `STATE_FLAG_MISSED_INPUT` of x(t+1)).

use std::path::{Path, PathBuf};

use nalgebra::DMatrix;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::Serialize;

use crate::algorithm::{AlgorithmError, Learner, LearnerConfig};
use crate::learn::Estimator;
use crate::learn::{BoundedLearner, Exploration, Strategy};
use crate::math::lstsq::OnlineLs;
use crate::math::scaled::ScaledVec;
use crate::protocol::{Header, STATE_FLAG_FALLBACK_INPUT, STATE_FLAG_MISSED_INPUT, StateMsg};
use crate::roles::RateLimitedLog;
use crate::roles::bounded::BoundedCore;
use crate::roles::estimator::wire::{PairUse, WireGain};
use crate::roles::estimator::{Counters, EstimatorCore};
use crate::roles::paper::{FitSummary, PaperCore, Phase, Timing};

/// Why a record cannot be replayed.
#[derive(Debug, thiserror::Error)]
pub enum ReplayError {
    #[error(
        "cannot read {path}: {source}; check the path (written by `stabilizer run --record FILE`)"
    )]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{path} line {line}: {message}")]
    Parse {
        path: PathBuf,
        line: usize,
        message: String,
    },
    #[error("{0}")]
    Unsupported(String),
    #[error(transparent)]
    Algorithm(#[from] AlgorithmError),
}

/// One recorded plant step.
#[derive(Debug, Clone, PartialEq)]
pub struct RecordRow {
    pub step: u64,
    pub x: Vec<f64>,
    pub u: Vec<f64>,
    pub gain_id: u64,
    pub missed: bool,
    /// Missed and served by the plant's fallback under `gain_id` (the
    /// `missed` column's 3): the live estimator fitted that pair.
    pub fallback: bool,
}

/// A `--record` CSV.
#[derive(Debug, Clone, PartialEq)]
pub struct Record {
    pub p: usize,
    pub r: usize,
    pub rows: Vec<RecordRow>,
}

impl Record {
    pub fn load(path: &Path) -> Result<Self, ReplayError> {
        let text = std::fs::read_to_string(path).map_err(|source| ReplayError::Io {
            path: path.to_path_buf(),
            source,
        })?;
        Self::parse(&text, path)
    }

    /// Parses the CSV text (`path` only names it in errors).
    pub fn parse(text: &str, path: &Path) -> Result<Self, ReplayError> {
        let err = |line: usize, message: String| ReplayError::Parse {
            path: path.to_path_buf(),
            line,
            message,
        };
        let mut lines = text.lines();
        let header = lines.next().ok_or_else(|| {
            err(
                1,
                "empty file; expected the header of a `--record` CSV".into(),
            )
        })?;
        let cols: Vec<&str> = header.split(',').collect();
        let p = cols.iter().filter(|c| c.starts_with('x')).count();
        let r = cols.iter().filter(|c| c.starts_with('u')).count();
        let expected = 2 + p + r + 4;
        if cols.first() != Some(&"step") || p == 0 || r == 0 || cols.len() != expected {
            return Err(err(
                1,
                format!(
                    "header `{header}` is not `step,time_ns,x0..,u0..,gain_id,episode,latency_ns,missed`"
                ),
            ));
        }
        let mut rows = Vec::new();
        for (i, line) in lines.enumerate() {
            let n = i + 2;
            if line.trim().is_empty() {
                continue;
            }
            let f: Vec<&str> = line.split(',').collect();
            if f.len() != expected {
                return Err(err(
                    n,
                    format!(
                        "{} fields, expected {expected} (a truncated record?)",
                        f.len()
                    ),
                ));
            }
            let num = |s: &str, what: &str| -> Result<f64, ReplayError> {
                s.parse::<f64>()
                    .map_err(|e| err(n, format!("{what} `{s}` is not a number: {e}")))
            };
            let int = |s: &str, what: &str| -> Result<u64, ReplayError> {
                s.parse::<u64>()
                    .map_err(|e| err(n, format!("{what} `{s}` is not a count: {e}")))
            };
            let x = f[2..2 + p]
                .iter()
                .map(|s| num(s, "state"))
                .collect::<Result<Vec<_>, _>>()?;
            let u = f[2 + p..2 + p + r]
                .iter()
                .map(|s| num(s, "input"))
                .collect::<Result<Vec<_>, _>>()?;
            rows.push(RecordRow {
                step: int(f[0], "step")?,
                x,
                u,
                gain_id: int(f[2 + p + r], "gain_id")?,
                missed: int(f[expected - 1], "missed")? != 0,
                fallback: int(f[expected - 1], "missed")? == 3,
            });
        }
        Ok(Record { p, r, rows })
    }
}

/// What the replayed learner concluded.
#[derive(Debug, Clone, Serialize)]
pub struct ReplayResult {
    pub strategy: String,
    pub steps: usize,
    pub fitted_pairs: usize,
    pub missed_pairs: usize,
    pub lost_steps: u64,
    pub phase: String,
    pub recoveries: usize,
    pub exploration_episodes: usize,
    /// Gains the learner decided on (exploration, recovery, final).
    pub gains_decided: usize,
    pub theta_hat: Option<Vec<Vec<f64>>>,
    pub learned_gain: Option<Vec<Vec<f64>>>,
    pub estimated_rho: Option<f64>,
    pub confidence_rho: Option<f64>,
    /// The recorded gain ids that the replayed learner issued agree with
    /// the ones the plant applied (the live decisions were reproduced).
    pub decisions_match: bool,
    /// Compared with a live report (`--compare`): theta_hat and the
    /// learned gain are equal bit for bit.
    pub bit_exact: Option<bool>,
    /// Why no theta_hat came out, if none did.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub fit_error: Option<String>,
}

fn check_dims(rec: &Record, (q, r): (&DMatrix<f64>, &DMatrix<f64>)) -> Result<(), ReplayError> {
    if (q.nrows(), r.nrows()) != (rec.p, rec.r) {
        return Err(ReplayError::Unsupported(format!(
            "the record has p = {}, r = {} but the configured system has Q {}x{} and R {}x{}; give the run's --system (or --config)",
            rec.p,
            rec.r,
            q.nrows(),
            q.ncols(),
            r.nrows(),
            r.ncols()
        )));
    }
    Ok(())
}

/// Replays `rec` through the learner of `cfg` and `strategy` (bounded:
/// [`BoundedCore`]; the paper's schedule: [`PaperCore`]) with cost
/// `(q, r)` and the run's `seed`. `lead` is the paper schedule's lead on a
/// restarted plant (the run's `lead_steps`, or the paper schedule's 20 ms worth of steps).
/// `limits`: the run's `[limits]` (the bounded learner's episode ends,
/// saturated rows and dither depend on them).
pub fn replay(
    rec: &Record,
    cfg: LearnerConfig,
    strategy: Strategy,
    (q, r): (&DMatrix<f64>, &DMatrix<f64>),
    seed: u64,
    lead: u64,
    limits: &crate::learn::Limits,
) -> Result<ReplayResult, ReplayError> {
    check_dims(rec, (q, r))?;
    if strategy.exploration == Exploration::Paper {
        return replay_paper(rec, cfg, strategy.estimator, (q, r), seed, lead);
    }
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut learner = BoundedLearner::new(cfg, strategy, q, r, &mut rng)?;
    learner.set_limits(limits.clone())?;
    // The run's first gain id (the estimator's id base) is the smallest
    // one the plant applied; apply steps only tag the gains sent.
    let base = rec
        .rows
        .iter()
        .map(|r| r.gain_id)
        .filter(|id| *id != 0)
        .min()
        .unwrap_or(1);
    let (mut core, g0) = BoundedCore::new(learner, 0, 0, 1, 0, base);
    let fed = feed(&mut core, rec, vec![g0], |_, _, _| {});
    let (fitted, missed, lost, decisions_match) =
        (fed.fitted, fed.missed, fed.lost, fed.decisions_match);
    let l = core.learner();
    let c = l.commitment();
    Ok(ReplayResult {
        strategy: strategy.label(),
        steps: rec.rows.len(),
        fitted_pairs: fitted,
        missed_pairs: missed,
        lost_steps: lost,
        phase: l.phase().name().into(),
        recoveries: l.counts().recoveries,
        exploration_episodes: l.counts().episodes,
        gains_decided: l.gains().len(),
        theta_hat: c.map(|c| crate::report::matrix_rows(&c.theta_hat)),
        learned_gain: c.map(|c| crate::report::matrix_rows(&c.lqr.l)),
        estimated_rho: c.map(|c| c.estimated_rho),
        confidence_rho: c.and_then(|c| c.confidence_rho),
        decisions_match,
        bit_exact: None,
        fit_error: l.failure().map(str::to_string),
    })
}

/// What feeding a record to a core found.
struct Fed {
    fitted: usize,
    missed: usize,
    lost: u64,
    /// Every gain the plant applied is one the replayed core sent.
    decisions_match: bool,
    sent: Vec<WireGain>,
}

/// Feeds every recorded state to `core` as the live loop passes it (the
/// one [`EstimatorCore::on_state`] of both learners): x(t+1) carries
/// u(t)'s gain id and deadline miss, which the record keeps with row t; a
/// step back to 0 is a restarted plant (a new session). `fitted(gain, x(t)
/// row, x(t+1) row)` sees each fitted pair. `sent`: the gains the core
/// sent at its start.
fn feed<C: EstimatorCore>(
    core: &mut C,
    rec: &Record,
    mut sent: Vec<WireGain>,
    mut fitted_pair: impl FnMut(usize, &RecordRow, &RecordRow),
) -> Fed {
    let (p, r) = (rec.p, rec.r);
    let mut counters = Counters::default();
    let mut log = RateLimitedLog::default();
    let (mut fitted, mut missed) = (0, 0);
    let mut session = 0;
    let mut prev: Option<&RecordRow> = None;
    for row in &rec.rows {
        if prev.is_some_and(|pv| row.step <= pv.step && row.step == 0) {
            session += 1;
            prev = None;
        }
        let (applied, flags) = match prev.filter(|pv| pv.step + 1 == row.step) {
            Some(pv) => (
                pv.gain_id,
                match (pv.missed, pv.fallback) {
                    (false, _) => 0,
                    (true, false) => STATE_FLAG_MISSED_INPUT,
                    (true, true) => STATE_FLAG_MISSED_INPUT | STATE_FLAG_FALLBACK_INPUT,
                },
            ),
            None => (0, 0),
        };
        let msg = StateMsg::new(
            Header::new(p, r, row.step, 0, flags),
            1,
            applied,
            session,
            &row.x,
        );
        let reaction = core.on_state(&msg, &mut counters, &mut log);
        sent.extend(reaction.send);
        match reaction.pair {
            Some(PairUse::Fitted { gain }) => {
                fitted += 1;
                if let Some(pv) = prev {
                    fitted_pair(gain, pv, row);
                }
            }
            Some(PairUse::OffSchedule) => missed += 1,
            _ => {}
        }
        prev = Some(row);
    }
    let decisions_match = rec
        .rows
        .iter()
        .filter(|row| row.gain_id != 0)
        .all(|row| sent.iter().any(|g| g.id == row.gain_id));
    Fed {
        fitted,
        missed,
        lost: counters.lost_samples,
        decisions_match,
        sent,
    }
}

/// Where the live estimator started the paper's schedule (episode 0's
/// first step), from the record: the first step whose input used episode
/// 0's gain (id 1), unless the steps just before it missed their inputs
/// (then the schedule may have started at any of them, but no earlier than
/// `lead` steps after the record's first step, where the live estimator
/// starts it when it sees the plant from its first state).
pub fn paper_schedule_start(rec: &Record, lead: u64) -> Option<u64> {
    let i = rec.rows.iter().position(|row| row.gain_id == 1)?;
    let first_applied = rec.rows[i].step;
    let earliest = rec.rows.first().map_or(0, |r| r.step) + lead;
    let mut start = first_applied;
    for row in rec.rows[..i].iter().rev() {
        if !(row.missed && row.step + 1 == start && row.step >= earliest) {
            break;
        }
        start = row.step;
    }
    Some(start)
}

/// The paper's schedule over a record: the schedule starts at the first
/// step whose input used episode 0's gain (id 1), as the live estimator
/// scheduled it; every state goes to [`PaperCore::on_state`] as the live
/// loop passes it (`applied_gain_id` and MISSED_INPUT of x(t+1) are u(t)'s
/// gain id and miss in the record).
fn replay_paper(
    rec: &Record,
    cfg: LearnerConfig,
    estimator: Estimator,
    (q, r): (&DMatrix<f64>, &DMatrix<f64>),
    seed: u64,
    lead: u64,
) -> Result<ReplayResult, ReplayError> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let learner = Learner::new(cfg, q, r, &mut rng)?;
    let start = paper_schedule_start(rec, lead).ok_or_else(|| {
        ReplayError::Unsupported(
            "no recorded step applied episode 0's gain (id 1): not a record of a paper-schedule run (give the run's --exploration)".into(),
        )
    })?;
    let timing = Timing {
        lead,
        switch_delay: 1,
        settle_steps: 0,
    };
    let (mut core, sent) = PaperCore::new(learner, start.saturating_sub(lead), 0, timing);
    // The paper's data does not depend on the estimator: `--estimator
    // pooled` refits the same pairs pooled, for comparison.
    let mut pooled = (estimator == Estimator::Pooled).then(|| OnlineLs::new(rec.p + rec.r, rec.p));
    let gains: Vec<DMatrix<f64>> = core.learner().gains().to_vec();
    let fed = feed(&mut core, rec, sent, |episode, pv, row| {
        if let Some(ls) = pooled.as_mut() {
            crate::sim::add_pooled_row(
                ls,
                &ScaledVec::from_plain(&pv.x),
                &gains[episode],
                &ScaledVec::from_plain(&row.x),
            );
        }
    });
    let (fitted, missed, lost, decisions_match) =
        (fed.fitted, fed.missed, fed.lost, fed.decisions_match);
    let sent = fed.sent;
    let k = core.learner().config().episodes;
    let mut fit_error = match core.phase() {
        Phase::FitFailed { error } => Some(error.clone()),
        _ => None,
    };
    let mut fit = match core.phase() {
        Phase::Learned(fit) => Some(fit.clone()),
        _ => None,
    };
    if let Some(ls) = &pooled {
        // The pooled estimate and its LQR gain replace the two-stage ones.
        fit = match ls.solve() {
            Err(e) => {
                fit_error = Some(format!(
                    "the pooled fit of the {} pairs failed: {e} (the paper's schedule drives the state over many orders of magnitude; the pooled fit needs the bounded state, see docs/guide/learners.md, \"Numerics, briefly\")",
                    ls.rows()
                ));
                None
            }
            Ok(theta) => Some(theta),
        }
        .and_then(|theta| {
            let sol = crate::math::dare::lqr_from_theta(&theta, q, r).ok()?;
            let a_cl = theta.columns(0, rec.p) + theta.columns(rec.p, rec.r) * &sol.l;
            Some(FitSummary {
                gain: Vec::new(),
                theta_hat: crate::report::matrix_rows(&theta),
                learned_gain: crate::report::matrix_rows(&sol.l),
                riccati_k: crate::report::matrix_rows(&sol.k),
                estimated_rho: crate::math::spectral_radius(&a_cl).unwrap_or(f64::INFINITY),
                skipped_episodes: Vec::new(),
                predicted_rms_norm: None,
            })
        });
    }
    let fit = fit.as_ref();
    Ok(ReplayResult {
        strategy: Strategy {
            estimator,
            ..Strategy::paper()
        }
        .label(),
        steps: rec.rows.len(),
        fitted_pairs: fitted,
        missed_pairs: missed,
        lost_steps: lost,
        phase: core.phase().name().into(),
        recoveries: 0,
        exploration_episodes: k,
        gains_decided: sent.len(),
        theta_hat: fit.map(|f| f.theta_hat.clone()),
        learned_gain: fit.map(|f| f.learned_gain.clone()),
        estimated_rho: fit.map(|f| f.estimated_rho),
        confidence_rho: None,
        decisions_match,
        bit_exact: None,
        fit_error,
    })
}

/// Compares with a live report (a run's `--json` output, or an estimator
/// report): theta_hat and the learned gain equal bit for bit.
pub fn compare(result: &mut ReplayResult, live: &serde_json::Value) -> bool {
    let est = live.get("estimator").unwrap_or(live);
    let rows =
        |v: &serde_json::Value| -> Option<Vec<Vec<f64>>> { serde_json::from_value(v.clone()).ok() };
    let same = |a: &Option<Vec<Vec<f64>>>, b: Option<Vec<Vec<f64>>>| match (a, b) {
        (Some(a), Some(b)) => {
            a.len() == b.len()
                && a.iter().zip(&b).all(|(x, y)| {
                    x.len() == y.len() && x.iter().zip(y).all(|(p, q)| p.to_bits() == q.to_bits())
                })
        }
        _ => false,
    };
    let ok = same(&result.theta_hat, rows(&est["theta_hat"]))
        && same(&result.learned_gain, rows(&est["learned_gain"]));
    result.bit_exact = Some(ok);
    ok
}

impl ReplayResult {
    pub fn render(&self) -> String {
        let m = |v: &Option<Vec<Vec<f64>>>| match v {
            Some(rows) => rows
                .iter()
                .map(|r| {
                    r.iter()
                        .map(|x| format!("{x:>10.5}"))
                        .collect::<Vec<_>>()
                        .join(" ")
                })
                .collect::<Vec<_>>()
                .join("\n    "),
            None => "-".into(),
        };
        format!(
            "replay: {} learner over {} recorded steps: {} pairs fitted, {} missed their deadline, {} steps lost\n\
             phase {}: {} exploration episodes, {} recoveries, {} gains decided; decisions match the run: {}\n\
             estimated rho {}   confidence rho_q {}\n{}  theta_hat:\n    {}\n  learned gain:\n    {}\n{}",
            self.strategy,
            self.steps,
            self.fitted_pairs,
            self.missed_pairs,
            self.lost_steps,
            self.phase,
            self.exploration_episodes,
            self.recoveries,
            self.gains_decided,
            if self.decisions_match { "yes" } else { "NO" },
            self.estimated_rho.map_or("-".into(), |v| format!("{v:.4}")),
            self.confidence_rho
                .map_or("-".into(), |v| format!("{v:.4}")),
            self.fit_error
                .as_ref()
                .map_or(String::new(), |e| format!("  no estimate: {e}\n")),
            m(&self.theta_hat),
            m(&self.learned_gain),
            match self.bit_exact {
                Some(true) =>
                    "bit for bit equal to the live run's theta_hat and learned gain: YES\n",
                Some(false) =>
                    "bit for bit equal to the live run's theta_hat and learned gain: NO\n",
                None => "",
            }
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sim::SimPlant;
    use crate::system::System;

    /// A simulated live run (controller rule, switch delay 2) written as a
    /// `--record` CSV, and what its core learned.
    fn recorded_run(seed: u64) -> (String, BoundedCore) {
        let sys = System::paper();
        let cfg = LearnerConfig {
            method: crate::algorithm::Method::Sf,
            episodes: 4,
            sigma: 1.0,
            horizon: 200,
            noise_floor: 1.0,
        };
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let learner = BoundedLearner::new(cfg, Strategy::safe(), &sys.q, &sys.r, &mut rng).unwrap();
        let (mut core, g0) = BoundedCore::new(learner, 9, 10, 2, 50, 1 << 50);
        let mut sent = vec![g0];
        let mut plant = SimPlant::new(&sys);
        let mut prng = ChaCha8Rng::seed_from_u64(seed + 1);
        let mut csv =
            String::from("step,time_ns,x0,x1,x2,u0,u1,u2,gain_id,episode,latency_ns,missed\n");
        let mut x = vec![0.0; 3];
        for step in 0..300u64 {
            let g = sent
                .iter()
                .filter(|g| g.apply_from <= step)
                .max_by_key(|g| (g.apply_from, g.id));
            // Every 37th input misses its deadline (hold: the last u).
            let missed = step % 37 == 36;
            let (u, id): (Vec<f64>, u64) = match g {
                Some(g) if !missed => (
                    (0..3)
                        .map(|i| (0..3).map(|j| g.l[i * 3 + j] * x[j]).sum())
                        .collect(),
                    g.id,
                ),
                _ => (vec![0.0; 3], 0),
            };
            csv.push_str(&format!(
                "{step},{},{},{},{},{},{},{},{id},0,0,{}\n",
                step * 1000,
                x[0],
                x[1],
                x[2],
                u[0],
                u[1],
                u[2],
                u8::from(missed)
            ));
            let next = plant.step_input(&u, &mut prng).unwrap();
            let (_, send) = core.on_pair(step, &x, id, missed, &next);
            sent.extend(send);
            x = next;
        }
        (csv, core)
    }

    #[test]
    fn a_replayed_record_reproduces_the_learner_bit_for_bit() {
        for seed in [1, 2, 3] {
            let (csv, live) = recorded_run(seed);
            let rec = Record::parse(&csv, Path::new("mem.csv")).unwrap();
            let sys = System::paper();
            let cfg = *live.learner().config();
            let out = replay(
                &rec,
                cfg,
                Strategy::safe(),
                (&sys.q, &sys.r),
                seed,
                10,
                &Default::default(),
            )
            .unwrap();
            let c = live
                .learner()
                .commitment()
                .expect("the live core committed");
            assert_eq!(out.phase, "learned");
            assert!(out.decisions_match);
            let theta = out.theta_hat.unwrap();
            let want = crate::report::matrix_rows(&c.theta_hat);
            let bits = |m: &Vec<Vec<f64>>| -> Vec<u64> {
                m.iter().flatten().map(|v| v.to_bits()).collect()
            };
            assert_eq!(bits(&theta), bits(&want), "seed {seed}");
            assert_eq!(
                bits(&out.learned_gain.unwrap()),
                bits(&crate::report::matrix_rows(&c.lqr.l))
            );
        }
    }

    #[test]
    fn the_paper_schedule_starts_before_missed_first_steps_but_not_before_the_lead() {
        let row = |step, gain_id, missed| RecordRow {
            step,
            x: vec![0.0],
            u: vec![0.0],
            gain_id,
            missed,
            fallback: false,
        };
        let rec = |rows| Record { p: 1, r: 1, rows };
        // Steps 14-21 missed (a slow start), episode 0 scheduled at 20 =
        // step 0 + lead: its gain is first seen applied at step 22.
        let mut rows: Vec<_> = (0..14).map(|s| row(s, 0, false)).collect();
        rows.extend((14..22).map(|s| row(s, 0, true)));
        rows.extend((22..30).map(|s| row(s, 1, false)));
        assert_eq!(paper_schedule_start(&rec(rows.clone()), 20), Some(20));
        // No misses before it: the first step under gain 1.
        let clean: Vec<_> = (0..30)
            .map(|s| row(s, if s < 20 { 0 } else { 1 }, false))
            .collect();
        assert_eq!(paper_schedule_start(&rec(clean), 20), Some(20));
        // An estimator that joined late (gain 1 first at 500, nothing missed).
        let late: Vec<_> = (0..510)
            .map(|s| row(s, if s < 500 { 0 } else { 1 }, false))
            .collect();
        assert_eq!(paper_schedule_start(&rec(late), 20), Some(500));
        // Never applied: not a paper-schedule record.
        rows.retain(|r| r.gain_id != 1);
        assert_eq!(paper_schedule_start(&rec(rows), 20), None);
    }

    #[test]
    fn a_bounded_record_replayed_as_the_papers_schedule_is_refused_by_name() {
        let (csv, live) = recorded_run(1);
        let rec = Record::parse(&csv, Path::new("mem.csv")).unwrap();
        let sys = System::paper();
        let e = replay(
            &rec,
            *live.learner().config(),
            Strategy::paper(),
            (&sys.q, &sys.r),
            1,
            10,
            &Default::default(),
        )
        .unwrap_err()
        .to_string();
        assert!(e.contains("not a record of a paper-schedule run"), "{e}");
        assert!(e.contains("--exploration"), "{e}");
    }

    #[test]
    fn malformed_records_are_refused_with_the_line() {
        let e = Record::parse(
            "step,time_ns,x0,u0,gain_id,episode,latency_ns,missed\n0,0,1.0,oops,1,0,0,0\n",
            Path::new("r.csv"),
        )
        .unwrap_err()
        .to_string();
        assert!(e.contains("line 2") && e.contains("oops"), "{e}");
        let e = Record::parse("a,b\n", Path::new("r.csv"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("line 1"), "{e}");
        assert!(Record::parse("", Path::new("r.csv")).is_err());
    }
}
