//! The simulated plant `x(t+1) = A x(t) + B u(t) + w(t)`, shared by the
//! offline sweep and the live plant process, and one offline replication of
//! SF or SP against it.
//!
//! Offline, the state is a [`ScaledVec`] (mantissa and power-of-two
//! exponent), so an exploding closed loop never overflows: a replication
//! whose state leaves f64's range is marked `exploded` (a plain f64
//! simulation would have overflowed there) and still gets an estimate.

use nalgebra::{DMatrix, DVector};
use rand::Rng;
use rand_distr::{Distribution, StandardNormal};

use crate::algorithm::{AlgorithmError, Learner, LearnerConfig, Method, Observation};
use crate::learn::{BoundedLearner, Decision, Estimator, Exploration, Strategy};
use crate::math::dare::lqr_from_theta;
use crate::math::lstsq::OnlineLs;
use crate::math::scaled::{ScaledVec, scale_pow2};
use crate::math::{spectral_norm, spectral_radius};
use crate::system::System;

/// A simulated plant with its own state.
#[derive(Debug, Clone)]
pub struct SimPlant {
    p: usize,
    r: usize,
    a: DMatrix<f64>,
    b: DMatrix<f64>,
    noise_std: f64,
    mult_noise: f64,
    state: ScaledVec,
}

impl SimPlant {
    pub fn new(system: &System) -> Self {
        SimPlant {
            p: system.p(),
            r: system.r_dim(),
            a: system.a.clone(),
            b: system.b.clone(),
            noise_std: system.noise_std,
            mult_noise: system.mult_noise,
            state: ScaledVec::from_plain(system.x0.as_slice()),
        }
    }

    pub fn p(&self) -> usize {
        self.p
    }

    pub fn r(&self) -> usize {
        self.r
    }

    pub fn state(&self) -> &ScaledVec {
        &self.state
    }

    /// The closed-loop matrix `A + B L`, row-major, for [`SimPlant::step_closed_loop`].
    pub fn closed_loop(&self, gain: &DMatrix<f64>) -> Vec<f64> {
        let d = &self.a + &self.b * gain;
        // nalgebra stores column-major: the transpose's storage is d row-major.
        d.transpose().as_slice().to_vec()
    }

    /// One step under `u = L x`, given `D = A + B L` row-major: overflow-safe.
    pub fn step_closed_loop<R: Rng + ?Sized>(&mut self, d: &[f64], rng: &mut R) {
        self.step_closed_loop_plus(d, &[], rng);
    }

    /// One step under `u = L x + extra` (`extra`: plain, r values, e.g.
    /// an exploration dither; empty: none), given `D = A + B L`
    /// row-major: overflow-safe.
    pub fn step_closed_loop_plus<R: Rng + ?Sized>(
        &mut self,
        d: &[f64],
        extra: &[f64],
        rng: &mut R,
    ) {
        let p = self.p;
        // B extra in mantissa units (x's power-of-two scale).
        let e = self.state.exp();
        let bu: Vec<f64> = if extra.is_empty() {
            Vec::new()
        } else {
            (0..p)
                .map(|i| {
                    extra
                        .iter()
                        .enumerate()
                        .map(|(j, v)| self.b[(i, j)] * scale_pow2(*v, -e))
                        .sum()
                })
                .collect()
        };
        let mut next = [0.0_f64; 32];
        let mut heap;
        let out: &mut [f64] = if p <= next.len() {
            &mut next[..p]
        } else {
            heap = vec![0.0; p];
            &mut heap
        };
        let m = self.state.mantissa();
        let noise_scale = scale_pow2(self.noise_std, -self.state.exp());
        for (i, o) in out.iter_mut().enumerate() {
            let row = &d[i * p..(i + 1) * p];
            let mut s = 0.0;
            for (dij, mj) in row.iter().zip(m) {
                s += dij * mj;
            }
            let z: f64 = StandardNormal.sample(rng);
            *o = s + noise_scale * z + bu.get(i).copied().unwrap_or(0.0);
        }
        if self.mult_noise > 0.0 {
            // State-proportional noise, in mantissa units: mult ||m||.
            let scale = self.mult_noise * m.iter().map(|v| v * v).sum::<f64>().sqrt();
            for o in out.iter_mut() {
                let z: f64 = StandardNormal.sample(rng);
                *o += scale * z;
            }
        }
        self.state.mantissa_mut().copy_from_slice(out);
        self.state.normalize();
    }

    /// One step with the open-loop input `u` (plain), overflow-safe: the
    /// certainty-equivalence baseline's white-noise excitation.
    pub fn step_open_loop<R: Rng + ?Sized>(&mut self, u: &[f64], rng: &mut R) {
        let p = self.p;
        let m = self.state.mantissa().to_vec();
        let e = self.state.exp();
        let noise_scale = scale_pow2(self.noise_std, -e);
        let mult = self.mult_noise * m.iter().map(|v| v * v).sum::<f64>().sqrt();
        let mut out = vec![0.0; p];
        for (i, o) in out.iter_mut().enumerate() {
            let mut s = 0.0;
            for (j, mj) in m.iter().enumerate() {
                s += self.a[(i, j)] * mj;
            }
            for (j, uj) in u.iter().enumerate() {
                s += self.b[(i, j)] * scale_pow2(*uj, -e);
            }
            let z: f64 = StandardNormal.sample(rng);
            *o = s + noise_scale * z;
        }
        if mult > 0.0 {
            for o in out.iter_mut() {
                let z: f64 = StandardNormal.sample(rng);
                *o += mult * z;
            }
        }
        self.state.mantissa_mut().copy_from_slice(&out);
        self.state.normalize();
    }

    /// One step with the plain input `u` (the live plant): returns the new
    /// plain state, or `None` once the state no longer fits in f64.
    pub fn step_input<R: Rng + ?Sized>(&mut self, u: &[f64], rng: &mut R) -> Option<Vec<f64>> {
        let x = DVector::from_vec(self.state.to_plain()?);
        let u = DVector::from_row_slice(u);
        let mult = self.mult_noise * x.norm();
        let mut next = &self.a * x + &self.b * u;
        for v in next.iter_mut() {
            let z: f64 = StandardNormal.sample(rng);
            *v += self.noise_std * z;
        }
        if mult > 0.0 {
            for v in next.iter_mut() {
                let z: f64 = StandardNormal.sample(rng);
                *v += mult * z;
            }
        }
        self.state = ScaledVec::from_plain(next.as_slice());
        self.state.to_plain()
    }
}

/// How one offline replication ended.
#[derive(Debug, Clone, PartialEq)]
pub struct Replication {
    /// `||theta_hat - theta0||_2`; infinite when no estimate could be made.
    pub error: f64,
    /// `rho(A0 + B0 L(theta_hat))`; infinite when no gain could be computed.
    pub spectral_radius: f64,
    /// `spectral_radius < 1`.
    pub stabilized: bool,
    /// The state left f64's range (or became non-finite) during exploration.
    pub exploded: bool,
    /// Rows left out of the per-episode fits (growth limit or non-finite).
    pub dropped_rows: usize,
    /// SP: rejected parameter draws.
    pub redraws: usize,
    /// Episodes left out of the joint fit (data could not identify `D_i`).
    pub skipped_episodes: usize,
    /// Why no estimate or no gain was produced, if so (short code).
    pub failure: Option<&'static str>,
    /// `log2` of the largest `||x||` over the run up to the commit (a log,
    /// so exploded runs past f64's range keep their value).
    pub peak_log2: f64,
    /// Steps from the start until the learned gain applies (the paper's
    /// schedule: `k floor(T / k)`); `None` if no gain was learned.
    pub steps_to_switch: Option<u64>,
    /// Bounded exploration: recovery phases entered.
    pub recoveries: usize,
    /// Pooled fits: the quantile of the sampled rho at the commit.
    pub confidence: Option<f64>,
}

/// Largest `log2 ||x||` that still fits in f64.
const F64_LOG2_MAX: f64 = 1024.0;

/// Runs SF or SP once against the simulated `system`. Configuration
/// errors (k too small, ...) are errors; everything that happens during the
/// run is an outcome in [`Replication`].
pub fn run_replication<R: Rng + ?Sized>(
    system: &System,
    cfg: LearnerConfig,
    rng: &mut R,
) -> Result<Replication, AlgorithmError> {
    run_paper(system, cfg, Estimator::TwoStage, rng)
}

/// Runs one replication of `strategy` (the paper's schedule with either
/// estimator, bounded exploration, or for [`Method::Ce`] the
/// certainty-equivalence baseline) against the simulated `system`.
pub fn run_learning<R: Rng + ?Sized>(
    system: &System,
    cfg: LearnerConfig,
    strategy: &Strategy,
    rng: &mut R,
) -> Result<Replication, AlgorithmError> {
    strategy.validate()?;
    if cfg.method == Method::Ce {
        return run_ce_replication(system, cfg, rng);
    }
    match strategy.exploration {
        Exploration::Paper => run_paper(system, cfg, strategy.estimator, rng),
        Exploration::Bounded | Exploration::Subspace => {
            run_bounded_replication(system, cfg, strategy, rng)
        }
    }
}

/// Adds the row `[x; G x] -> x_next` (x's power-of-two scale) to a pooled fit.
pub(crate) fn add_pooled_row(
    ls: &mut OnlineLs,
    x: &ScaledVec,
    gain: &DMatrix<f64>,
    x_next: &ScaledVec,
) {
    let xm = x.mantissa();
    let (r, p) = gain.shape();
    let mut z = Vec::with_capacity(p + r);
    z.extend_from_slice(xm);
    for i in 0..r {
        z.push((0..p).map(|j| gain[(i, j)] * xm[j]).sum());
    }
    let shift = x_next.exp() - x.exp();
    let y: Vec<f64> = x_next
        .mantissa()
        .iter()
        .map(|v| scale_pow2(*v, shift))
        .collect();
    // A non-finite row is refused by the fit and simply not added.
    let _ = ls.add_row(&z, &y, x.exp());
}

fn run_paper<R: Rng + ?Sized>(
    system: &System,
    cfg: LearnerConfig,
    estimator: Estimator,
    rng: &mut R,
) -> Result<Replication, AlgorithmError> {
    let mut pooled = (estimator == Estimator::Pooled)
        .then(|| OnlineLs::new(system.p() + system.r_dim(), system.p()));
    let mut learner = Learner::new(cfg, &system.q, &system.r, rng)?;
    let mut plant = SimPlant::new(system);
    let mut exploded = false;
    let mut d = Vec::new();
    let mut prev = plant.state().clone();
    let mut peak_log2 = prev.log2_norm();
    for t in 0..learner.total_steps() as u64 {
        let e = learner.episode_of(t).expect("t is inside the schedule");
        if t == learner.episode_start(e) {
            d = plant.closed_loop(&learner.gains()[e]);
        }
        plant.step_closed_loop(&d, rng);
        let next = plant.state();
        if !next.is_finite() || next.log2_norm() > F64_LOG2_MAX {
            exploded = true;
        }
        if next.is_finite() {
            peak_log2 = peak_log2.max(next.log2_norm());
        }
        let obs = learner.observe(t, &prev, next);
        if obs == Observation::DroppedNonFinite {
            exploded = true;
        }
        if obs == Observation::Used
            && let Some(pooled) = pooled.as_mut()
        {
            let e = learner.episode_of(t).expect("t is inside the schedule");
            add_pooled_row(pooled, &prev, &learner.gains()[e], next);
        }
        prev.clone_from(next);
        if !prev.is_finite() {
            break;
        }
    }
    let dropped_rows = learner
        .episode_summaries()
        .iter()
        .map(|e| e.dropped_growth + e.dropped_nonfinite)
        .sum();
    let mut out = Replication {
        error: f64::INFINITY,
        spectral_radius: f64::INFINITY,
        stabilized: false,
        exploded,
        dropped_rows,
        redraws: learner.redraws(),
        skipped_episodes: 0,
        failure: None,
        peak_log2,
        steps_to_switch: None,
        recoveries: 0,
        confidence: None,
    };
    let estimate = match &pooled {
        None => learner.estimate_theta().map(|est| {
            out.skipped_episodes = est.skipped.len();
            est.theta_hat
        }),
        Some(ls) => ls.solve().map_err(|source| AlgorithmError::EpisodeFit {
            episode: 0,
            used: ls.rows(),
            dropped: dropped_rows,
            source,
        }),
    };
    let theta_hat = match estimate {
        Ok(theta) => theta,
        Err(e) => {
            out.failure = Some(failure_code(&e));
            return Ok(out);
        }
    };
    judge_estimate(&mut out, system, &theta_hat, learner.total_steps() as u64);
    Ok(out)
}

/// One replication of bounded exploration ([`BoundedLearner`]): the plant
/// steps under whatever gain the learner decides, from the next step on.
fn run_bounded_replication<R: Rng + ?Sized>(
    system: &System,
    cfg: LearnerConfig,
    strategy: &Strategy,
    rng: &mut R,
) -> Result<Replication, AlgorithmError> {
    let mut learner = BoundedLearner::new(cfg, *strategy, &system.q, &system.r, rng)?;
    let mut plant = SimPlant::new(system);
    let mut id = learner.current();
    let mut d = plant.closed_loop(&learner.gains()[id].gain);
    let mut prev = plant.state().clone();
    let mut peak_log2 = prev.log2_norm();
    let mut exploded = false;
    // The learner commits or fails by 2 T; the bound is a guard only.
    let mut dither = Vec::new();
    for t in 0..(2 * cfg.horizon as u64 + 1) {
        // The dither a dithered gain adds (what the controller adds live:
        // the same numbers, so the fit knows the input exactly).
        dither.clear();
        dither.extend(crate::protocol::dither(
            &learner.gains()[id].dither_std,
            id as u64,
            t,
        ));
        plant.step_closed_loop_plus(&d, &dither, rng);
        let next = plant.state();
        if !next.is_finite() || next.log2_norm() > F64_LOG2_MAX {
            exploded = true;
        }
        if next.is_finite() {
            peak_log2 = peak_log2.max(next.log2_norm());
        }
        if let Decision::Apply(new) = learner.observe_dithered(t, &prev, id, &dither, next) {
            id = new;
            d = plant.closed_loop(&learner.gains()[id].gain);
        }
        prev.clone_from(next);
        if learner.is_done() || !prev.is_finite() {
            break;
        }
    }
    let counts = learner.counts();
    let mut out = Replication {
        error: f64::INFINITY,
        spectral_radius: f64::INFINITY,
        stabilized: false,
        exploded,
        dropped_rows: counts.dropped_nonfinite,
        redraws: counts.redraws,
        skipped_episodes: 0,
        failure: None,
        peak_log2,
        steps_to_switch: None,
        recoveries: counts.recoveries,
        confidence: learner.last_confidence(),
    };
    match learner.commitment() {
        Some(c) => {
            out.error = spectral_norm(&(&c.theta_hat - system.theta())).unwrap_or(f64::INFINITY);
            let rho = spectral_radius(&(&system.a + &system.b * &c.lqr.l)).unwrap_or(f64::INFINITY);
            out.spectral_radius = rho;
            out.stabilized = rho < 1.0;
            out.steps_to_switch = Some(c.step + 1);
            out.confidence = c.confidence_rho;
        }
        None => out.failure = Some("fit_failed"),
    }
    Ok(out)
}

/// The certainty-equivalence baseline: `u(t) ~ N(0, sigma^2 I)` open loop
/// for T steps, pooled least squares of `x(t+1)` on `[x(t); u(t)]`, then
/// the LQR gain of the estimate. The state is a [`ScaledVec`], so an
/// unstable open loop never overflows (its input then vanishes next to the
/// state in f64 and the fit loses rank: a counted failure).
pub fn run_ce_replication<R: Rng + ?Sized>(
    system: &System,
    cfg: LearnerConfig,
    rng: &mut R,
) -> Result<Replication, AlgorithmError> {
    if !(cfg.sigma.is_finite() && cfg.sigma > 0.0) {
        return Err(AlgorithmError::BadSigma(cfg.sigma));
    }
    let (p, r) = (system.p(), system.r_dim());
    let mut plant = SimPlant::new(system);
    let mut ls = OnlineLs::new(p + r, p);
    let mut prev = plant.state().clone();
    let mut peak_log2 = prev.log2_norm();
    let mut exploded = false;
    let mut dropped = 0;
    let mut u = vec![0.0; r];
    for _ in 0..cfg.horizon {
        for v in u.iter_mut() {
            let z: f64 = StandardNormal.sample(rng);
            *v = cfg.sigma * z;
        }
        plant.step_open_loop(&u, rng);
        let next = plant.state();
        if !next.is_finite() || next.log2_norm() > F64_LOG2_MAX {
            exploded = true;
        }
        if !next.is_finite() {
            break;
        }
        peak_log2 = peak_log2.max(next.log2_norm());
        let e = prev.exp();
        let mut z = prev.mantissa().to_vec();
        z.extend(u.iter().map(|v| scale_pow2(*v, -e)));
        let shift = next.exp() - e;
        let y: Vec<f64> = next
            .mantissa()
            .iter()
            .map(|v| scale_pow2(*v, shift))
            .collect();
        if ls.add_row(&z, &y, e).is_err() {
            dropped += 1;
        }
        prev.clone_from(next);
    }
    let mut out = Replication {
        error: f64::INFINITY,
        spectral_radius: f64::INFINITY,
        stabilized: false,
        exploded,
        dropped_rows: dropped,
        redraws: 0,
        skipped_episodes: 0,
        failure: None,
        peak_log2,
        steps_to_switch: None,
        recoveries: 0,
        confidence: None,
    };
    let theta_hat = match ls.solve() {
        Ok(t) if t.iter().all(|v| v.is_finite()) => t,
        _ => {
            out.failure = Some("episode_unidentifiable");
            return Ok(out);
        }
    };
    judge_estimate(&mut out, system, &theta_hat, cfg.horizon as u64);
    Ok(out)
}

/// What a replication's estimate `theta_hat` is worth against the truth:
/// its error, and the true closed-loop rho of the gain it gives (switched
/// to after `steps` steps), or `no_learned_gain`.
fn judge_estimate(out: &mut Replication, system: &System, theta_hat: &DMatrix<f64>, steps: u64) {
    out.error = spectral_norm(&(theta_hat - system.theta())).unwrap_or(f64::INFINITY);
    match lqr_from_theta(theta_hat, &system.q, &system.r) {
        Ok(sol) => {
            let rho = spectral_radius(&(&system.a + &system.b * &sol.l)).unwrap_or(f64::INFINITY);
            out.spectral_radius = rho;
            out.stabilized = rho < 1.0;
            out.steps_to_switch = Some(steps);
        }
        Err(_) => out.failure = Some("no_learned_gain"),
    }
}

fn failure_code(e: &AlgorithmError) -> &'static str {
    match e {
        AlgorithmError::EpisodeFit { .. } => "episode_unidentifiable",
        AlgorithmError::JointRankDeficient { .. } => "joint_rank_deficient",
        AlgorithmError::LearnedGain(_) => "no_learned_gain",
        _ => "invalid_config",
    }
}
