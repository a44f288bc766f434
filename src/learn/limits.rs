//! The plant's limits in its own units, and its noise level learned from
//! the states it showed before anyone explored.

use serde::{Deserialize, Serialize};

use super::*;
use crate::algorithm::AlgorithmError;

/// The plant's limits in its own units, per coordinate: `|x_j| <=
/// state[j]`, `|u_i| <= input[i]`; a 0 entry (or an empty list) is no
/// limit. The config's `[limits]` section. The learner ends an
/// exploration episode before a state limit is predicted to be crossed,
/// the controller saturates its input at the input limits, and a row whose
/// input was saturated is fitted with the clipped input (the one applied).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Limits {
    pub state: Vec<f64>,
    pub input: Vec<f64>,
}

/// An exploration episode ends once the state is predicted (one step
/// ahead at its current growth) to pass this fraction of a state limit...
pub const EPISODE_LIMIT_FRACTION: f64 = 0.5;
/// ... and the first episodes, which no recovery separates, at this one.
pub const FIRST_EPISODES_LIMIT_FRACTION: f64 = 0.25;
/// Exploration dither: at most this fraction of each input's limit...
pub const DITHER_FRACTION: f64 = 0.1;
/// ... and at most the size whose steady response alone, through the
/// fit's closed loop under the episode's gain, has a standard deviation of
/// this fraction of any state limit.
pub const DITHER_STATE_FRACTION: f64 = 0.1;
/// The dither of an input is off once the gains' variety alone excited
/// it (variance per row) this many times the dither's variance.
pub const DITHER_OFF_EXCITATION: f64 = 4.0;

impl Limits {
    /// No limit at all.
    pub fn is_empty(&self) -> bool {
        self.state.iter().chain(&self.input).all(|v| *v <= 0.0)
    }

    /// Checks what holds for any plant: every value finite and >= 0, at
    /// most as many as a loop carries.
    pub fn check_values(&self) -> Result<(), String> {
        for (name, v) in [("state", &self.state), ("input", &self.input)] {
            if let Some(bad) = v.iter().find(|x| !(x.is_finite() && **x >= 0.0)) {
                return Err(format!(
                    "{name} limit {bad}: each must be a finite number >= 0 (0: no limit)"
                ));
            }
            if v.len() > crate::protocol::MAX_STATES {
                return Err(format!(
                    "{} {name} limits; a loop carries at most {}",
                    v.len(),
                    crate::protocol::MAX_STATES
                ));
            }
        }
        Ok(())
    }

    /// Checks the values ([`Self::check_values`]) and the lengths against
    /// the plant (`p` states, `r` inputs).
    pub fn validate(&self, p: usize, r: usize) -> Result<(), AlgorithmError> {
        self.check_values().map_err(AlgorithmError::Dimension)?;
        for (name, v, n) in [("state", &self.state, p), ("input", &self.input, r)] {
            if !v.is_empty() && v.len() != n {
                return Err(AlgorithmError::Dimension(format!(
                    "{} {name} limits for a plant of {n} {name}s; give one per {name} (0: none) or none at all",
                    v.len()
                )));
            }
        }
        Ok(())
    }

    /// `max_j |x_j| / state[j]` over the limited coordinates (0 if none).
    pub fn state_fraction(&self, x: &[f64]) -> f64 {
        self.state
            .iter()
            .zip(x)
            .filter(|(l, _)| **l > 0.0)
            .map(|(l, v)| v.abs() / l)
            .fold(0.0, f64::max)
    }

    /// Some input coordinate is at or past its limit: the plant applied a
    /// clipped input, not `u`.
    pub fn saturates(&self, u: &[f64]) -> bool {
        self.input
            .iter()
            .zip(u)
            .any(|(l, v)| *l > 0.0 && v.abs() >= *l)
    }

    /// `u` clipped to the input limits, in place.
    pub fn clip_input(&self, u: &mut [f64]) {
        for (v, l) in u.iter_mut().zip(&self.input) {
            if *l > 0.0 {
                *v = v.clamp(-l, *l);
            }
        }
    }
}

/// The plant's noise level per coordinate, learned from the states seen
/// before exploration (under zero input): the smaller of the RMS of
/// `||x||` and of `||x(t+1) - x(t)||`, over `sqrt(p)`. An initial offset
/// raises the first, slow open-loop dynamics barely move the second, and
/// both are at least the noise. `None` for fewer than two states or a
/// level that is not a positive finite number.
pub fn estimate_noise_floor(states: &[Vec<f64>]) -> Option<f64> {
    let p = states.first()?.len();
    if states.len() < 2 || p == 0 {
        return None;
    }
    let rms = |v: &mut dyn Iterator<Item = f64>| {
        let (s, n) = v.fold((0.0, 0usize), |(s, n), x| (s + x * x, n + 1));
        (s / n.max(1) as f64).sqrt()
    };
    let level = rms(&mut states.iter().map(|x| crate::math::norm2(x)));
    let steps = rms(&mut states.windows(2).map(|w| {
        let d: Vec<f64> = w[1].iter().zip(&w[0]).map(|(a, b)| a - b).collect();
        crate::math::norm2(&d)
    }));
    let floor = level.min(steps) / (p as f64).sqrt();
    (floor.is_finite() && floor > 0.0).then_some(floor)
}

impl BoundedLearner {
    /// Sets the plant's limits (before the first observation); checks
    /// their lengths.
    pub fn set_limits(&mut self, limits: Limits) -> Result<(), AlgorithmError> {
        limits.validate(self.p, self.r)?;
        self.limits = limits;
        // Gains issued before (the first one), not yet applied, take the
        // limits' dither and scale too.
        let dither = if self.is_subspace() {
            self.subspace_dither()
        } else {
            self.limit_dither()
        };
        let scale = self.exploration_scale();
        let sf = self.cfg.method != crate::algorithm::Method::Sp && !self.is_subspace();
        for g in self.gains.iter_mut() {
            if g.kind == GainKind::Exploration && g.rows() == 0 {
                g.dither_std = dither.clone();
                if sf {
                    for (i, s) in scale.iter().enumerate() {
                        g.gain.row_mut(i).scale_mut(*s);
                    }
                }
            }
        }
        Ok(())
    }

    pub fn limits(&self) -> &Limits {
        &self.limits
    }

    /// Sets the noise level the thresholds scale with (learned from the
    /// plant's first states, before the first exploration row); from then
    /// on it also follows the fit's residual noise where that is higher
    /// ([`Self::adapt_noise_floor`]): a few quiet first states understate
    /// a plant's process noise.
    pub fn set_noise_floor(&mut self, noise_floor: f64) -> Result<(), AlgorithmError> {
        if !(noise_floor.is_finite() && noise_floor > 0.0) {
            return Err(AlgorithmError::BadNoiseFloor(noise_floor));
        }
        self.cfg.noise_floor = noise_floor;
        self.noise_learned = true;
        if self.is_subspace() {
            // The free response's dither scales with the noise level.
            let dither = self.subspace_dither();
            for g in self.gains.iter_mut() {
                if g.kind == GainKind::Exploration && g.rows() == 0 {
                    g.dither_std = dither.clone();
                }
            }
        }
        Ok(())
    }

    /// A learned noise level rises to the fit's residual noise (its
    /// standard deviation per coordinate) when that is higher, at every
    /// recovery gain: the recovery target and the peak bound then follow
    /// the plant's own noise. A configured level stays.
    pub(super) fn adapt_noise_floor(&mut self) {
        if !self.noise_learned || self.pooled.rows() < 3 * (self.p + self.r) {
            return;
        }
        if let Some(v) = self.noise_variance()
            && v.is_finite()
            && v.sqrt() > self.cfg.noise_floor
        {
            self.cfg.noise_floor = v.sqrt();
        }
    }

    /// The state limit fraction at which the current exploration episode
    /// ends: the lower one until a recovery gain exists (the episodes
    /// before it have nothing to bring the state back with).
    pub(super) fn limit_fraction(&self) -> f64 {
        if self.counts.recoveries == 0 {
            FIRST_EPISODES_LIMIT_FRACTION
        } else {
            EPISODE_LIMIT_FRACTION
        }
    }

    /// Exploration episodes before the first fit and recovery: the paper's
    /// `1 + ceil(r / p)`, since `u = L x` under one gain cannot tell `B`
    /// from `A`; one when the pooled fit's inputs carry a dither, which
    /// separates them within one episode (a plant near its limits cannot
    /// wait for a second episode).
    pub(super) fn episodes_before_recovery(&self) -> usize {
        if self.dithered_pooled() {
            1
        } else {
            crate::algorithm::min_episodes(self.p, self.r)
        }
    }

    /// Exploration is anchored on the fit: once a recovery gain exists and
    /// the pooled fit's inputs carry a dither, an exploration episode
    /// applies the LQR gain of the current (prior-held) fit with the
    /// dither on top instead of a random gain. The dither alone separates
    /// `B` from `A` (a random gain is needed only for `u = L x` without
    /// one), and under a gain that holds the plant the state stays near
    /// its noise level, far from its limits, while every row excites. The
    /// episode is twice `p + r` rows, the confidence is checked every `p +
    /// r` of them, and an episode that kept the state in bounds is
    /// followed by the next one, anchored on the refreshed fit, with no
    /// recovery between them. An anchor that does not hold ends its
    /// episode at the limit or the peak bound like any other, and a
    /// recovery follows.
    pub(super) fn anchored(&self) -> bool {
        self.counts.recoveries > 0 && self.dithered_pooled()
    }

    /// The exploration carries a dither and the fit is pooled.
    pub(super) fn dithered_pooled(&self) -> bool {
        self.has_dither() && self.strategy.estimator == Estimator::Pooled
    }

    /// Exploration carries a dither: the plant has an input limit, the
    /// scale of input it can take. (Without one the paper's random gains
    /// excite, unbounded.)
    pub(super) fn has_dither(&self) -> bool {
        self.limits.input.iter().any(|l| *l > 0.0)
    }

    /// The dither's ceiling per input: a tenth of the input limit (the
    /// plant's own scale of input), none for an input without a limit;
    /// empty without input limits. The first episode, before any fit,
    /// carries it.
    pub fn limit_dither(&self) -> Vec<f64> {
        if !self.has_dither() {
            return Vec::new();
        }
        self.limits
            .input
            .iter()
            .map(|l| if *l > 0.0 { DITHER_FRACTION * l } else { 0.0 })
            .collect()
    }

    /// The dither of exploration gain `gain`, per input, sized from what
    /// the learner has estimated (empty: none). Excites a quiet plant in
    /// every input direction, which `u = L x` alone cannot (x follows the
    /// closed loop). Starting from [`Self::limit_dither`]:
    /// 1. **kept inside the state limits**: at most the size whose steady
    ///    response through the fit's closed loop `A_hat + B_hat gain` has a
    ///    standard deviation of [`DITHER_STATE_FRACTION`] of each state
    ///    limit ([`Self::dither_state_caps`]);
    /// 2. **off where the plant's own data already excite**: zero for an
    ///    input that the gains' variety alone (the feedback input's
    ///    variance per row left unexplained by the state,
    ///    [`Self::gain_variety_excitation`]) excited by
    ///    [`DITHER_OFF_EXCITATION`] times the dither's variance. (A partial
    ///    top-up measured worse on the cart-pole: BENCHMARKS.md.)
    pub(super) fn dither_for(&self, gain: &DMatrix<f64>) -> Vec<f64> {
        let mut d = self.limit_dither();
        if d.is_empty() {
            return d;
        }
        if let Some(caps) = self.dither_state_caps(gain) {
            for (di, c) in d.iter_mut().zip(caps) {
                *di = di.min(c);
            }
        }
        if let Some(v) = self.gain_variety_excitation() {
            for (di, vi) in d.iter_mut().zip(v) {
                if vi >= DITHER_OFF_EXCITATION * *di * *di {
                    *di = 0.0;
                }
            }
        }
        d
    }

    /// Per input `i`: the largest dither whose steady response alone,
    /// through the fit's closed loop under `gain`, keeps every limited
    /// coordinate's standard deviation within [`DITHER_STATE_FRACTION`]
    /// of its limit (`P = Acl P Acl' + b_i b_i'`, `b_i` the fit's input
    /// column). Infinite for an input the fit says does not reach a
    /// limited coordinate or whose loop it does not hold (that episode's
    /// limit stop guards it). `None` without state limits or a fit.
    pub(super) fn dither_state_caps(&self, gain: &DMatrix<f64>) -> Option<Vec<f64>> {
        let (p, r) = (self.p, self.r);
        if self.limits.state.iter().all(|l| *l <= 0.0)
            || self.pooled.rows() < p + r
            || gain.shape() != (r, p)
        {
            return None;
        }
        let theta = self.pooled.solve_with_prior(self.prior_weight()).ok()?;
        let a_cl = theta.columns(0, p) + theta.columns(p, r) * gain;
        Some(
            (0..r)
                .map(|i| {
                    let b = theta.column(p + i);
                    let Some(cov) =
                        crate::settle::stationary_covariance(&a_cl, &(b * b.transpose()))
                    else {
                        return f64::INFINITY;
                    };
                    self.limits
                        .state
                        .iter()
                        .enumerate()
                        .filter(|(j, l)| **l > 0.0 && cov[(*j, *j)] > 0.0)
                        .map(|(j, l)| DITHER_STATE_FRACTION * l / cov[(j, j)].sqrt())
                        .fold(f64::INFINITY, f64::min)
                })
                .collect(),
        )
    }

    /// Per input: the variance per fitted row of the feedback input `gain
    /// x` left unexplained by the state (the residual of regressing it on
    /// `x` over every fitted row): the excitation the gains' variety gave
    /// the fit, the dither apart. Zero under one gain. `None` before more
    /// rows than states.
    pub(super) fn gain_variety_excitation(&self) -> Option<Vec<f64>> {
        let ls = self.excite.as_ref()?;
        if ls.rows() <= self.p {
            return None;
        }
        let n = ls.rows() as f64;
        Some(
            ls.residual_ss_per_output()?
                .into_iter()
                .map(|v| v / n)
                .collect(),
        )
    }

    /// Per input, the factor on an SF exploration gain's row: with an
    /// input limit `U_i`, the gain's input at the peak bound (`||x|| = P
    /// noise sqrt(p)`) is a tenth of `U_i` for `sigma = 1`; the dither
    /// excites, the gain only varies the closed loop (a plant whose
    /// inputs are limited cannot take the paper's unit-variance gains in
    /// its own units). 1 without a limit.
    pub(super) fn exploration_scale(&self) -> Vec<f64> {
        let state_scale = self.strategy.peak_bound * self.cfg.noise_floor * (self.p as f64).sqrt();
        (0..self.r)
            .map(|i| match self.limits.input.get(i) {
                Some(u) if *u > 0.0 && state_scale > 0.0 => DITHER_FRACTION * u / state_scale,
                _ => 1.0,
            })
            .collect()
    }

    /// Steps the state runs on under the current gain after a decision
    /// (1 + the driver's switch delay): the limit check looks this far
    /// ahead.
    pub fn set_lookahead(&mut self, steps: u32) {
        self.lookahead = steps.max(1);
    }

    /// The state `x_next` (after `x`) is predicted, [`Self::set_lookahead`]
    /// steps ahead at its current growth, to pass the episode's fraction
    /// of a state limit.
    pub(super) fn near_limit(&self, x: &[f64], x_next: &[f64]) -> bool {
        let now = self.limits.state_fraction(x_next);
        if now == 0.0 {
            return false;
        }
        let before = self.limits.state_fraction(x);
        let growth = if before > 0.0 {
            (now / before).max(1.0)
        } else {
            1.0
        };
        now * growth.powi(self.lookahead.max(1) as i32) >= self.limit_fraction()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn limits_measure_the_nearest_coordinate_and_saturation() {
        let l = Limits {
            state: vec![1.0, 0.2, 0.0, 0.0],
            input: vec![3.0],
        };
        l.validate(4, 1).unwrap();
        assert!(l.validate(3, 1).is_err());
        assert!((l.state_fraction(&[0.5, 0.15, 100.0, -7.0]) - 0.75).abs() < 1e-12);
        assert!(l.saturates(&[-3.0]) && !l.saturates(&[2.9]));
        let mut u = [4.0];
        l.clip_input(&mut u);
        assert_eq!(u, [3.0]);
        assert!(Limits::default().is_empty());
    }

    #[test]
    fn the_noise_floor_comes_from_the_quieter_of_level_and_steps() {
        // Far from zero but barely moving: the steps decide.
        let states: Vec<Vec<f64>> = (0..4).map(|i| vec![5.0 + 0.01 * i as f64, 5.0]).collect();
        let f = estimate_noise_floor(&states).unwrap();
        assert!(f < 0.01 && f > 0.001, "{f}");
        // Near zero and noisy: the level decides.
        let states = vec![vec![0.01, -0.01], vec![-0.012, 0.008], vec![0.009, 0.011]];
        let f = estimate_noise_floor(&states).unwrap();
        assert!(f > 0.005 && f < 0.015, "{f}");
        assert!(estimate_noise_floor(&states[..1]).is_none());
        assert!(estimate_noise_floor(&[vec![0.0], vec![0.0]]).is_none());
    }
}
