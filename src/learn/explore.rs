//! The bounded learner's state machine: its construction, the episodes
//! and recoveries, the commit, the extension and the safe gain.

use nalgebra::DMatrix;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};

use super::*;
use crate::algorithm::{AlgorithmError, LearnerConfig, MAX_REDRAWS, Method, min_episodes};
use crate::math::dare::{DareSolution, lqr_from_theta};
use crate::math::lstsq::OnlineLs;
use crate::math::scaled::{ScaledVec, scale_pow2};
use crate::math::spectral_radius;
use crate::math::splitmix64 as splitmix;

impl BoundedLearner {
    /// Validates the configuration and draws the first exploration gain.
    pub fn new<R: Rng + ?Sized>(
        cfg: LearnerConfig,
        strategy: Strategy,
        q_cost: &DMatrix<f64>,
        r_cost: &DMatrix<f64>,
        rng: &mut R,
    ) -> Result<Self, AlgorithmError> {
        strategy.validate()?;
        if strategy.exploration == Exploration::Paper {
            return Err(AlgorithmError::Strategy(
                "BoundedLearner runs bounded or subspace exploration; the paper's schedule is algorithm::Learner".into(),
            ));
        }
        let (p, r) = (q_cost.nrows(), r_cost.nrows());
        if q_cost.ncols() != p || r_cost.ncols() != r || p == 0 || r == 0 {
            return Err(AlgorithmError::Dimension(format!(
                "Q is {:?} and R is {:?}; both must be square and non-empty",
                q_cost.shape(),
                r_cost.shape()
            )));
        }
        if cfg.method == Method::Ce {
            return Err(AlgorithmError::NotALearner);
        }
        let min_k = min_episodes(p, r);
        if cfg.episodes < min_k {
            return Err(AlgorithmError::TooFewEpisodes {
                k: cfg.episodes,
                p,
                r,
                min_k,
            });
        }
        if cfg.horizon < cfg.episodes {
            return Err(AlgorithmError::HorizonTooShort {
                horizon: cfg.horizon,
                k: cfg.episodes,
            });
        }
        if !(cfg.sigma.is_finite() && cfg.sigma > 0.0) {
            return Err(AlgorithmError::BadSigma(cfg.sigma));
        }
        if !(cfg.noise_floor.is_finite() && cfg.noise_floor > 0.0) {
            return Err(AlgorithmError::BadNoiseFloor(cfg.noise_floor));
        }
        let mut me = BoundedLearner {
            cfg,
            strategy,
            p,
            r,
            q_cost: q_cost.clone(),
            r_cost: r_cost.clone(),
            seed: rng.next_u64(),
            gains: Vec::new(),
            pooled: OnlineLs::new(p + r, p),
            phase: Phase::Exploring { episode: 0 },
            current: 0,
            seg_rows: 0,
            rec_min_log2: f64::INFINITY,
            deadline: cfg.horizon as u64,
            counts: Counts::default(),
            last_confidence: None,
            commitment: None,
            failure: None,
            limits: Limits::default(),
            lookahead: 1,
            noise_learned: false,
            sub: Default::default(),
            excite: None,
        };
        if me.is_subspace() {
            me.start_free_response();
            return Ok(me);
        }
        match me.start_episode() {
            Decision::Apply(_) if me.phase != Phase::FitFailed => Ok(me),
            _ => Err(AlgorithmError::NoStabilizableDraw {
                episode: 0,
                draws: MAX_REDRAWS,
                sigma: cfg.sigma,
            }),
        }
    }

    pub fn config(&self) -> &LearnerConfig {
        &self.cfg
    }

    pub fn strategy(&self) -> &Strategy {
        &self.strategy
    }

    pub fn p(&self) -> usize {
        self.p
    }

    pub fn r(&self) -> usize {
        self.r
    }

    pub fn phase(&self) -> Phase {
        self.phase
    }

    /// Learned or FitFailed: nothing more to decide.
    pub fn is_done(&self) -> bool {
        matches!(self.phase, Phase::Learned | Phase::FitFailed)
    }

    /// The id of the gain the learner wants applied now.
    pub fn current(&self) -> usize {
        self.current
    }

    /// Every gain issued so far, by id.
    pub fn gains(&self) -> &[IssuedGain] {
        &self.gains
    }

    /// Gain `id` (r x p); `None` if never issued.
    pub fn gain(&self, id: usize) -> Option<&DMatrix<f64>> {
        self.gains.get(id).map(|g| &g.gain)
    }

    pub fn counts(&self) -> Counts {
        self.counts
    }

    pub fn commitment(&self) -> Option<&Commitment> {
        self.commitment.as_ref()
    }

    /// Why the learner ended in FitFailed.
    pub fn failure(&self) -> Option<&str> {
        self.failure.as_deref()
    }

    /// The last confidence figure computed (quantile of the sampled rho).
    pub fn last_confidence(&self) -> Option<f64> {
        self.last_confidence
    }

    /// The noise variance per state the fit leaves as residual (pooled:
    /// its residuals; two-stage: row-weighted over the gains' fits), for
    /// the steady-state level the learned loop predicts ([`crate::settle`]).
    pub fn noise_variance(&self) -> Option<f64> {
        if self.is_subspace() {
            // The reduced fit's residuals (the full fit has too few rows
            // for a large plant).
            return self
                .subspace_noise_variance()
                .or_else(|| self.pooled.residual_variance());
        }
        if self.strategy.estimator == Estimator::Pooled {
            return self.pooled.residual_variance();
        }
        let (mut sum, mut w) = (0.0, 0.0);
        for g in &self.gains {
            if let Some(v) = g.fit.residual_variance() {
                sum += v * g.fit.rows() as f64;
                w += g.fit.rows() as f64;
            }
        }
        (w > 0.0).then(|| sum / w).filter(|v| v.is_finite())
    }

    /// Pairs in the pooled fit.
    pub fn rows(&self) -> usize {
        self.pooled.rows()
    }

    /// Rows of the peak bound's definition: `m = p + 1`.
    pub(super) fn min_rows(&self) -> usize {
        self.p + 1
    }

    /// Rows after which a recovery that has not reached the recovery
    /// level is re-judged: `2 (p + r)`, enough new rows to move the fit.
    pub(super) fn recovery_stall(&self) -> usize {
        2 * (self.p + self.r)
    }

    pub(super) fn episode_cap(&self) -> usize {
        (self.cfg.horizon / self.cfg.episodes).max(self.min_rows())
    }

    pub(super) fn bound_log2(&self) -> f64 {
        let min_k = min_episodes(self.p, self.r);
        let p = if self.counts.episodes + 1 < min_k {
            self.strategy.peak_bound.powf(1.0 / min_k as f64)
        } else {
            self.strategy.peak_bound
        };
        (p * self.cfg.noise_floor).log2()
    }

    /// The per-step growth an exploration gain needs to take the state
    /// from the recovery level to the peak bound within an episode's row
    /// cap: `(P noise / recovery level)^(1 / cap)` (>= 1).
    pub fn growth_floor(&self) -> f64 {
        let ratio = self.strategy.peak_bound * self.cfg.noise_floor / self.recovery_level();
        ratio.max(1.0).powf(1.0 / self.episode_cap() as f64)
    }

    /// The recovery target, `3 sqrt(p) noise_floor`.
    pub fn recovery_level(&self) -> f64 {
        3.0 * (self.p as f64).sqrt() * self.cfg.noise_floor
    }

    /// Feeds the pair `(x(t), x(t+1))` whose input was `u(t) = G x(t)` with
    /// `G` = gain `applied`. Rows under any issued exploration or recovery
    /// gain are fitted; decisions look only at rows under the current gain
    /// (in a live loop the previous gain may still apply for a few steps).
    pub fn observe(
        &mut self,
        t: u64,
        x: &ScaledVec,
        applied: usize,
        x_next: &ScaledVec,
    ) -> Decision {
        self.observe_dithered(t, x, applied, &[], x_next)
    }

    /// [`Self::observe`] for a pair whose input was `G x(t) + dither`
    /// (`dither`: the values added at `t`, empty for none).
    pub fn observe_dithered(
        &mut self,
        t: u64,
        x: &ScaledVec,
        applied: usize,
        dither: &[f64],
        x_next: &ScaledVec,
    ) -> Decision {
        let p = self.p;
        let Some(g) = self.gains.get(applied) else {
            self.counts.unknown_gain += 1;
            return Decision::Keep;
        };
        if matches!(g.kind, GainKind::Learned | GainKind::Safe) {
            return Decision::Keep;
        }
        if x.len() != p || x_next.len() != p || !x.is_finite() || !x_next.is_finite() {
            self.counts.dropped_nonfinite += 1;
            return Decision::Keep;
        }
        if !self.fit_row(x, applied, dither, x_next) {
            return Decision::Keep;
        }
        if applied != self.current || self.is_done() {
            return Decision::Keep;
        }
        self.seg_rows += 1;
        // Beyond f64 is far past any limit.
        let near_limit = !self.limits.state.is_empty()
            && match (x.to_plain(), x_next.to_plain()) {
                (Some(a), Some(b)) => self.near_limit(&a, &b),
                _ => true,
            };
        if self.is_subspace() {
            return self.subspace_row(t, x_next.log2_norm(), near_limit);
        }
        match self.phase {
            Phase::Exploring { .. } => self.explored_row(t, x_next.log2_norm(), near_limit),
            Phase::Recovering => self.recovery_row(t, x_next.log2_norm(), near_limit),
            Phase::Learned | Phase::FitFailed => Decision::Keep,
        }
    }

    /// Adds the pair's row `2^e [x_m, u_m | y_m]` (e = x's exponent) to the
    /// pooled fit and gain `applied`'s own; an input past a limit enters
    /// clipped to it, as the controller applied it (counted as
    /// saturated). `false`: the row could not be taken (not finite), the
    /// pair is dropped.
    fn fit_row(
        &mut self,
        x: &ScaledVec,
        applied: usize,
        dither: &[f64],
        x_next: &ScaledVec,
    ) -> bool {
        let (p, r) = (self.p, self.r);
        let e = x.exp();
        let shift = x_next.exp() - e;
        let y: Vec<f64> = x_next
            .mantissa()
            .iter()
            .map(|v| scale_pow2(*v, shift))
            .collect();
        let xm = x.mantissa();
        let g = &self.gains[applied];
        let mut z = Vec::with_capacity(p + r);
        z.extend_from_slice(xm);
        let feedback: Vec<f64> = (0..r)
            .map(|i| (0..p).map(|j| g.gain[(i, j)] * xm[j]).sum::<f64>())
            .collect();
        for (i, f) in feedback.iter().enumerate() {
            let d = dither.get(i).map_or(0.0, |d| scale_pow2(*d, -e));
            z.push(f + d);
        }
        let mut u_true: Vec<f64> = z[p..].iter().map(|v| scale_pow2(*v, e)).collect();
        let saturated = self.limits.saturates(&u_true);
        if saturated {
            // The controller (and a plant's fallback) saturates at the
            // input limits: the input the plant applied is the clipped one,
            // and the row is fitted with it. These rows come where the
            // state is largest, the best excited of all.
            self.counts.saturated += 1;
            self.limits.clip_input(&mut u_true);
            for (zi, u) in z[p..].iter_mut().zip(&u_true) {
                *zi = scale_pow2(*u, -e);
            }
        }
        let g = &mut self.gains[applied];
        // The gain's own closed-loop fit (`x(t+1) = D x(t)`) holds only for
        // rows whose input was the gain's: a saturated one stays out of it.
        if self.pooled.add_row(&z, &y, e).is_err()
            || (!saturated && g.fit.add_row(xm, &y, e).is_err())
        {
            self.counts.dropped_nonfinite += 1;
            return false;
        }
        if self.has_dither() && !self.is_subspace() {
            // The gains' own excitation of the inputs, for the dither's size.
            let excite = self.excite.get_or_insert_with(|| OnlineLs::new(p, r));
            // A non-finite row was refused above; a refusal here only
            // leaves the dither larger.
            let _ = excite.add_row(xm, &feedback, e);
        }
        if self.is_subspace() {
            let xm = xm.to_vec();
            self.subspace_keep_row(&xm, &y, &z[p..], e);
        }
        true
    }

    /// A row under the current exploration gain (`lx` = log2 ||x(t+1)||):
    /// the episode ends at the peak bound, before a state limit, at its
    /// row cap or at the deadline.
    fn explored_row(&mut self, t: u64, lx: f64, near_limit: bool) -> Decision {
        let anchored = self.anchored();
        let cap = if anchored {
            self.recovery_stall()
        } else {
            self.episode_cap()
        };
        let past_bound = self.seg_rows >= self.min_rows() && lx > self.bound_log2();
        let end = past_bound || near_limit || self.seg_rows >= cap || t + 1 >= self.deadline;
        if !end {
            // Under an anchored gain the state stays near its level and
            // every row adds excitation: the confidence is checked as the
            // rows come, not only at the episode's end.
            if anchored
                && self.strategy.commit == Commit::Confidence
                && self.seg_rows % (self.p + self.r) == 0
                && let Some(d) = self.try_confident(t)
            {
                return d;
            }
            return Decision::Keep;
        }
        if near_limit {
            self.counts.limit_stops += 1;
        }
        self.counts.episodes += 1;
        // An anchored episode that kept the state in bounds goes straight
        // on to the next one, anchored on the refreshed fit: no recovery
        // is needed.
        self.after_episode(t, !(anchored && !past_bound && !near_limit))
    }

    /// A row under the current recovery gain: recovered (then the
    /// confidence check, or the next episode), a refit when the state
    /// doubled or heads for a state limit, a re-judged stall.
    fn recovery_row(&mut self, t: u64, lx: f64, near_limit: bool) -> Decision {
        if t + 1 >= self.deadline {
            return self.commit(t);
        }
        if lx <= self.recovery_level().log2() {
            // Recovered: the moment to check the confidence (once per
            // recovery, so the checks are few and each has the recovery's
            // data in).
            if self.strategy.commit == Commit::Confidence
                && let Some(d) = self.try_confident(t)
            {
                return d;
            }
            return self.start_episode();
        }
        let heading_for_a_limit = near_limit && lx > self.rec_min_log2;
        if (self.seg_rows >= 2 && lx > self.rec_min_log2 + 1.0) || heading_for_a_limit {
            // The state doubled under this recovery gain (or grows toward a
            // state limit): refit with the recovery data in and retry with
            // the new gain.
            self.counts.refits += 1;
            if let Ok((_, sol)) = self.recovery_fit() {
                return self.issue_recovery(sol.l);
            }
        }
        if self.seg_rows % self.recovery_stall() == 0 {
            // The gain holds the state but has not brought it down to the
            // recovery level: its rows are in the fit now. The confident
            // commit checks again; otherwise refit with them and retry (the
            // same gain would hover on).
            if self.strategy.commit == Commit::Confidence
                && let Some(d) = self.try_confident(t)
            {
                return d;
            }
            if self.anchored() && !near_limit {
                // Held, at a level above the recovery target (the noise
                // through a slow closed loop): explore under the refreshed
                // fit's gain instead of hovering without excitation.
                return self.start_episode();
            }
            self.counts.refits += 1;
            if let Ok((_, sol)) = self.recovery_fit() {
                return self.issue_recovery(sol.l);
            }
        }
        self.rec_min_log2 = self.rec_min_log2.min(lx);
        Decision::Keep
    }

    /// After an exploration episode: the commit (schedule, confidence or
    /// the deadline), else a recovery from the refreshed fit (`recover`;
    /// from the first `episodes_before_recovery` on), else the next
    /// episode.
    pub(super) fn after_episode(&mut self, t: u64, recover: bool) -> Decision {
        let at_deadline = t + 1 >= self.deadline;
        match self.strategy.commit {
            Commit::Schedule if self.counts.episodes >= self.cfg.episodes || at_deadline => {
                return self.commit(t);
            }
            Commit::Confidence if at_deadline => return self.commit(t),
            Commit::Confidence => {
                if let Some(d) = self.try_confident(t) {
                    return d;
                }
            }
            Commit::Schedule => {}
        }
        if recover
            && self.counts.episodes >= self.episodes_before_recovery()
            && let Ok((_, sol)) = self.recovery_fit()
        {
            self.counts.recoveries += 1;
            return self.issue_recovery(sol.l);
        }
        self.start_episode()
    }

    pub(super) fn issue(
        &mut self,
        kind: GainKind,
        gain: DMatrix<f64>,
        episode: Option<usize>,
    ) -> Decision {
        let dither_std = if kind == GainKind::Exploration {
            self.dither_for(&gain)
        } else {
            Vec::new()
        };
        self.gains.push(IssuedGain {
            kind,
            gain,
            episode,
            dither_std,
            fit: OnlineLs::new(self.p, self.p),
        });
        self.current = self.gains.len() - 1;
        self.seg_rows = 0;
        Decision::Apply(self.current)
    }

    pub(super) fn issue_recovery(&mut self, l: DMatrix<f64>) -> Decision {
        self.adapt_noise_floor();
        self.phase = Phase::Recovering;
        self.rec_min_log2 = f64::INFINITY;
        self.issue(GainKind::Recovery, l, None)
    }

    /// Draws the next exploration gain from its own generator (seeded by
    /// the learner's seed and the episode number).
    pub(super) fn start_episode(&mut self) -> Decision {
        let episode = self
            .gains
            .iter()
            .filter(|g| g.kind == GainKind::Exploration)
            .count();
        if self.anchored() {
            // Anchored on the current fit: its LQR gain, the dither
            // excites (see `anchored`).
            if let Ok((_, sol)) = self.recovery_fit() {
                self.adapt_noise_floor();
                self.phase = Phase::Exploring { episode };
                return self.issue(GainKind::Exploration, sol.l, Some(episode));
            }
        }
        let mut rng = ChaCha8Rng::seed_from_u64(splitmix(self.seed ^ splitmix(episode as u64)));
        let sigma = self.cfg.sigma;
        let (p, r) = (self.p, self.r);
        let mut normal = || -> f64 {
            let z: f64 = StandardNormal.sample(&mut rng);
            sigma * z
        };
        // With an estimate, a draw predicted not to grow fast enough to
        // reach the bound within the episode would spend its episode at the
        // noise level, where its rows carry little information: redraw it.
        let est = (self.counts.episodes >= min_episodes(p, r))
            .then(|| self.fit().ok().map(|(th, _)| th))
            .flatten();
        let grow = self.growth_floor();
        let mut best: Option<(f64, DMatrix<f64>)> = None;
        let mut slow = 0;
        let scale = self.exploration_scale();
        let gain = loop {
            let gain = match self.cfg.method {
                Method::Sf | Method::Ce => DMatrix::from_fn(r, p, |i, _| scale[i] * normal()),
                Method::Sp => {
                    let mut found = None;
                    for _ in 0..MAX_REDRAWS {
                        let theta = DMatrix::from_fn(p, p + r, |_, _| normal());
                        match lqr_from_theta(&theta, &self.q_cost, &self.r_cost) {
                            Ok(sol) => {
                                found = Some(sol.l);
                                break;
                            }
                            Err(_) => self.counts.redraws += 1,
                        }
                    }
                    match found {
                        Some(l) => l,
                        None => {
                            return self.fail(format!(
                            "SP: {MAX_REDRAWS} random parameters in a row had no stabilizing Riccati solution for episode {episode}; sigma = {sigma} may be degenerate"
                        ));
                        }
                    }
                }
            };
            let Some(th) = &est else {
                break gain;
            };
            let rho =
                spectral_radius(&(th.columns(0, p) + th.columns(p, r) * &gain)).unwrap_or(0.0);
            if rho >= grow {
                break gain;
            }
            self.counts.slow_draws += 1;
            slow += 1;
            if best.as_ref().is_none_or(|(b, _)| rho > *b) {
                best = Some((rho, gain));
            }
            if slow >= MAX_SLOW_DRAWS {
                // None grows fast enough: the fastest of them.
                break best.map(|(_, g)| g).unwrap_or_else(|| DMatrix::zeros(r, p));
            }
        };
        self.phase = Phase::Exploring { episode };
        self.issue(GainKind::Exploration, gain, Some(episode))
    }

    pub(super) fn commit_with(
        &mut self,
        t: u64,
        theta: DMatrix<f64>,
        sol: DareSolution,
        confidence: Option<f64>,
    ) -> Decision {
        let estimated_rho = self.estimated_rho(&theta, &sol.l);
        let l = sol.l.clone();
        let margin = self.confidence_margin(estimated_rho);
        self.commitment = Some(Commitment {
            theta_hat: theta,
            lqr: sol,
            estimated_rho,
            confidence_rho: confidence,
            confident: confidence.is_some_and(|q| q < margin),
            step: t,
            rows: self.pooled.rows(),
        });
        self.phase = Phase::Learned;
        self.issue(GainKind::Learned, l, None)
    }

    /// Commits to the current fit at the deadline. A fit that fails, or
    /// (confidence commit) is not confident, means more exploration up to
    /// a second budget T; at its end a confidence commit takes the fit as
    /// it is (`confident: false`) and a failed fit fails safe.
    pub(super) fn commit(&mut self, t: u64) -> Decision {
        let can_extend = t + 1 < 2 * self.cfg.horizon as u64;
        match self.fit() {
            Ok((theta, sol)) => {
                let confidence = match self.strategy.estimator {
                    Estimator::Pooled => self.confidence_rho(&theta, &sol.l),
                    Estimator::TwoStage => None,
                };
                let confident = confidence.is_some_and(|q| self.confident(q, &theta, &sol.l));
                if self.strategy.commit == Commit::Confidence && !confident && can_extend {
                    return self.extend();
                }
                self.commit_with(t, theta, sol, confidence)
            }
            Err(_) if can_extend => self.extend(),
            Err(e) => self.fail(e.to_string()),
        }
    }

    pub(super) fn extend(&mut self) -> Decision {
        self.deadline = 2 * self.cfg.horizon as u64;
        self.counts.extensions += 1;
        if self.phase == Phase::Recovering {
            // Recover first; exploration resumes once the state is back.
            return Decision::Keep;
        }
        match self.recovery_fit() {
            Ok((_, sol)) => {
                self.counts.recoveries += 1;
                self.issue_recovery(sol.l)
            }
            Err(_) => self.start_episode(),
        }
    }

    /// FitFailed: the safe gain is the last recovery gain (the LQR gain of
    /// an estimate), or zero input if there was none. Never a random gain.
    pub(super) fn fail(&mut self, why: String) -> Decision {
        let safe = self
            .gains
            .iter()
            .rev()
            .find(|g| g.kind == GainKind::Recovery)
            .map(|g| g.gain.clone())
            .unwrap_or_else(|| DMatrix::zeros(self.r, self.p));
        self.failure = Some(why);
        self.phase = Phase::FitFailed;
        self.issue(GainKind::Safe, safe, None)
    }
}
