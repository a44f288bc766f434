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

use crate::algorithm::{AlgorithmError, Learner, LearnerConfig, Observation};
use crate::math::dare::lqr_from_theta;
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
        let p = self.p;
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
            *o = s + noise_scale * z;
        }
        self.state.mantissa_mut().copy_from_slice(out);
        self.state.normalize();
    }

    /// One step with the plain input `u` (the live plant): returns the new
    /// plain state, or `None` once the state no longer fits in f64.
    pub fn step_input<R: Rng + ?Sized>(&mut self, u: &[f64], rng: &mut R) -> Option<Vec<f64>> {
        let x = DVector::from_vec(self.state.to_plain()?);
        let u = DVector::from_row_slice(u);
        let mut next = &self.a * x + &self.b * u;
        for v in next.iter_mut() {
            let z: f64 = StandardNormal.sample(rng);
            *v += self.noise_std * z;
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
    let mut learner = Learner::new(cfg, &system.q, &system.r, rng)?;
    let mut plant = SimPlant::new(system);
    let mut exploded = false;
    let mut d = Vec::new();
    let mut prev = plant.state().clone();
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
        if learner.observe(t, &prev, next) == Observation::DroppedNonFinite {
            exploded = true;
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
    };
    let theta_hat = match learner.estimate_theta() {
        Ok(est) => {
            out.skipped_episodes = est.skipped.len();
            est.theta_hat
        }
        Err(e) => {
            out.failure = Some(failure_code(&e));
            return Ok(out);
        }
    };
    out.error = spectral_norm(&(&theta_hat - system.theta())).unwrap_or(f64::INFINITY);
    match lqr_from_theta(&theta_hat, &system.q, &system.r) {
        Ok(sol) => {
            let rho = spectral_radius(&(&system.a + &system.b * &sol.l)).unwrap_or(f64::INFINITY);
            out.spectral_radius = rho;
            out.stabilized = rho < 1.0;
        }
        Err(_) => out.failure = Some("no_learned_gain"),
    }
    Ok(out)
}

fn failure_code(e: &AlgorithmError) -> &'static str {
    match e {
        AlgorithmError::EpisodeFit { .. } => "episode_unidentifiable",
        AlgorithmError::JointRankDeficient { .. } => "joint_rank_deficient",
        AlgorithmError::LearnedGain(_) => "no_learned_gain",
        _ => "invalid_config",
    }
}
