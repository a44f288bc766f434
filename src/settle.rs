//! How the state settles after the learned gain is switched in, measured
//! the same way by the plant and the estimator, and the honest verdict for
//! a plant whose truth is unknown: the state settled only when it came
//! down to the steady-state level that the learned closed loop and the
//! fit's residual noise predict (the discrete Lyapunov equation), over
//! enough steps to tell. Pure: no I/O.

use nalgebra::DMatrix;
use serde::{Deserialize, Serialize};

/// The settled level is the RMS of the last tenth of the post-switch
/// norms, at least this many of them.
const SETTLED_TAIL_MIN: usize = 4;

/// The verdict looks at the last quarter of the post-switch norms, at
/// least this many: the median of a stationary process's norm over 20
/// samples is within a factor of 3 of its level except with negligible
/// probability.
pub const VERDICT_TAIL_MIN: usize = 20;

/// Fewer post-switch steps than this are too few to tell.
pub const VERDICT_MIN_STEPS: usize = 2 * VERDICT_TAIL_MIN;

/// The tail's median norm may sit this far above the predicted RMS level
/// and still count as settled: sampling spread (about 1.5x at 20 samples)
/// times the model error of a stabilizing fit (a true closed loop of
/// spectral radius 0.8 where the fit says 0.5 raises the level 1.6x). The
/// median of a stationary norm is below its RMS, so this is no looser than
/// comparing RMS with RMS.
pub const VERDICT_FACTOR: f64 = 3.0;

/// The tail's median norm may sit this far above the plant's own level
/// before anyone explored (the RMS of the states seen then, the
/// reference) and still count as settled. The reference is the RMS of a
/// few states, so it spreads (a chi distribution of few degrees of
/// freedom, 2x either way for three states); a learned closed loop of
/// spectral radius up to 0.98 (a slow mode the cost does not speed up,
/// as a cart-pole's cart) holds its noise at up to 5x the open loop's
/// one-step level. A plant that fell or ran off sits far above where it
/// started (a pole lying on its stop: 100-300x).
pub const REFERENCE_FACTOR: f64 = 10.0;

/// Decay metrics of one run (all `None` until there is data for them).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct SettleMetrics {
    /// ||x|| of the first state with the learned gain applied.
    pub norm_at_switch: Option<f64>,
    /// RMS of ||x|| before the switch.
    pub exploration_rms_norm: Option<f64>,
    /// RMS of ||x|| over the last tenth of the post-switch states.
    pub settled_rms_norm: Option<f64>,
    /// Post-switch steps until ||x|| first fell below 3x the settled RMS.
    pub steps_to_settle: Option<u64>,
}

fn rms(v: &[f64]) -> f64 {
    (v.iter().map(|x| x * x).sum::<f64>() / v.len().max(1) as f64).sqrt()
}

/// The median of `v` (`NaN` for none).
fn median(v: &[f64]) -> f64 {
    let mut s = v.to_vec();
    s.sort_by(f64::total_cmp);
    crate::math::quantile(&s, 0.5)
}

/// The metrics of `exploration` (norms before the switch) and `after`
/// (norms from the first state with the learned gain applied on).
pub fn settle_metrics(exploration: &[f64], after: &[f64]) -> SettleMetrics {
    let mut m = SettleMetrics {
        exploration_rms_norm: (!exploration.is_empty()).then(|| rms(exploration)),
        norm_at_switch: after.first().copied(),
        ..SettleMetrics::default()
    };
    if after.len() > SETTLED_TAIL_MIN {
        let tail = &after[after.len() - (after.len() / 10).max(SETTLED_TAIL_MIN)..];
        let settled = rms(tail);
        m.settled_rms_norm = Some(settled);
        m.steps_to_settle = after
            .iter()
            .position(|x| *x <= 3.0 * settled)
            .map(|i| i as u64);
    }
    m
}

/// The norms a role collects: under exploration, and after the switch.
#[derive(Debug, Clone, Default)]
pub struct Decay {
    exploration: Vec<f64>,
    after: Vec<f64>,
    /// Per post-switch state, its fraction of the nearest state limit
    /// ([`crate::learn::Limits::state_fraction`]); empty without limits.
    after_fraction: Vec<f64>,
}

impl Decay {
    pub fn exploring(&mut self, norm: f64) {
        self.exploration.push(norm);
    }

    /// A post-switch state: its norm and (with state limits; else 0) its
    /// fraction of the nearest limit.
    pub fn after_switch(&mut self, norm: f64, limit_fraction: f64) {
        self.after.push(norm);
        if limit_fraction > 0.0 || !self.after_fraction.is_empty() {
            self.after_fraction.resize(self.after.len() - 1, 0.0);
            self.after_fraction.push(limit_fraction);
        }
    }

    pub fn after(&self) -> &[f64] {
        &self.after
    }

    /// The post-switch states' fractions of their nearest state limit
    /// (empty: no limit, or none ever approached).
    pub fn after_fraction(&self) -> &[f64] {
        &self.after_fraction
    }

    pub fn metrics(&self) -> SettleMetrics {
        settle_metrics(&self.exploration, &self.after)
    }
}

/// RMS of ||x|| in the steady state of `x(t+1) = a_cl x(t) + w(t)` with
/// white noise of variance `noise_var` in every state: `sqrt(trace P)`,
/// `P = a_cl P a_cl' + noise_var I` ([`stationary_covariance`]). `None`
/// when `a_cl` is not stable or the numbers leave f64.
pub fn stationary_rms(a_cl: &DMatrix<f64>, noise_var: f64) -> Option<f64> {
    let p = a_cl.nrows();
    if !noise_var.is_finite() || noise_var < 0.0 {
        return None;
    }
    let pm = stationary_covariance(a_cl, &(DMatrix::<f64>::identity(p, p) * noise_var))?;
    let tr = pm.trace();
    (tr.is_finite() && tr >= 0.0).then(|| tr.sqrt())
}

/// The steady-state covariance `P = a_cl P a_cl' + w` of `x(t+1) = a_cl
/// x(t) + w(t)`, `w(t)` white with covariance `w`, by doubling: `P =
/// sum_j A^j W A'^j` in `log2` of the horizon steps. `None` when `a_cl` is
/// not square and stable, `w` not of its size, or the numbers leave f64.
pub fn stationary_covariance(a_cl: &DMatrix<f64>, w: &DMatrix<f64>) -> Option<DMatrix<f64>> {
    let p = a_cl.nrows();
    if p == 0 || a_cl.ncols() != p || w.shape() != (p, p) || !w.iter().all(|v| v.is_finite()) {
        return None;
    }
    if crate::math::spectral_radius(a_cl).is_none_or(|rho| rho >= 1.0) {
        return None;
    }
    let mut pm = w.clone();
    let mut a = a_cl.clone();
    for _ in 0..64 {
        pm += &a * &pm * a.transpose();
        a = &a * &a;
        if !pm.iter().all(|v| v.is_finite()) {
            return None;
        }
        if a.norm() < 1e-17 {
            break;
        }
    }
    Some(pm)
}

/// The steady-state RMS of ||x|| that the fit predicts for gain `l`:
/// [`stationary_rms`] of `A_hat + B_hat l` (`theta_hat = [A_hat, B_hat]`)
/// under the fit's residual noise variance.
pub fn predicted_rms(
    theta_hat: &DMatrix<f64>,
    l: &DMatrix<f64>,
    noise_var: Option<f64>,
) -> Option<f64> {
    let p = theta_hat.nrows();
    let r = l.nrows();
    if theta_hat.ncols() != p + r || l.ncols() != p {
        return None;
    }
    let a_cl = theta_hat.columns(0, p) + theta_hat.columns(p, r) * l;
    stationary_rms(&a_cl, noise_var?)
}

/// Whether the state settled where the learned closed loop predicts.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
pub struct SettleVerdict {
    /// `settled`; `not_yet_settled` (too few steps, or still above the
    /// level the fit predicts); `not_settled` (far from where the plant
    /// started, or the plant terminated the run); `unknown` (nothing
    /// independent of the fit to compare with).
    pub verdict: String,
    /// The predicted steady-state RMS of ||x||.
    pub predicted_rms_norm: Option<f64>,
    /// The plant's own level before exploration: the RMS of ||x|| over the
    /// states seen before the first exploration gain applied.
    #[serde(default)]
    pub reference_rms_norm: Option<f64>,
    /// Median of ||x|| over the window judged (the last quarter of the
    /// post-switch states, at least [`VERDICT_TAIL_MIN`]): the figure the
    /// verdict compares with the predicted level.
    pub window_median_norm: Option<f64>,
    /// RMS of ||x|| over the same window (above the median by far when a
    /// transient, such as a stall of the loop, fell inside it).
    pub window_rms_norm: Option<f64>,
    pub window_steps: usize,
    /// Why, in words.
    pub reason: String,
}

impl SettleVerdict {
    pub fn settled(&self) -> bool {
        self.verdict == "settled"
    }
}

/// Judges the post-switch norms `after` against the level the fit
/// predicts and against evidence from the plant itself: `reference`, its
/// own level before anyone explored (the RMS of `||x||` over the states
/// seen then), or, for a plant that declared state limits, `fractions`
/// (each post-switch state's fraction of its nearest limit, as long as
/// `after`; empty: no limits). Settled only when the state is back near
/// the fit's level and either within [`REFERENCE_FACTOR`] of the
/// reference or, all through the window, within
/// [`crate::learn::EPISODE_LIMIT_FRACTION`] of every limit, and no limit
/// was crossed after the switch: a bad fit that predicts a huge level
/// cannot pass a plant lying far from where it started, and a plant held
/// at a small offset (a cart a few centimetres off its centre) is not
/// failed for it. No evidence: `unknown`.
pub fn verdict(
    after: &[f64],
    predicted_rms: Option<f64>,
    reference: Option<f64>,
    fractions: &[f64],
) -> SettleVerdict {
    let Some(level) = predicted_rms.filter(|l| l.is_finite() && *l > 0.0) else {
        return SettleVerdict {
            verdict: "unknown".into(),
            reason: "no steady-state level to compare with (no stable learned closed loop or no noise estimate)".into(),
            window_steps: after.len(),
            ..SettleVerdict::default()
        };
    };
    if after.len() < VERDICT_MIN_STEPS {
        return SettleVerdict {
            verdict: "not_yet_settled".into(),
            predicted_rms_norm: Some(level),
            reference_rms_norm: reference,
            window_steps: after.len(),
            reason: format!(
                "only {} steps after the switch; at least {VERDICT_MIN_STEPS} are needed to tell (run longer: --settle-steps)",
                after.len()
            ),
            ..SettleVerdict::default()
        };
    }
    let window = &after[after.len() - (after.len() / 4).max(VERDICT_TAIL_MIN)..];
    let (med, w) = (median(window), rms(window));
    // The end of the window too: a transient that has not decayed by the
    // last states is not settled, however quiet the window was before it.
    let end = median(&window[window.len() - VERDICT_TAIL_MIN..]);
    let n = window.len();
    let mut v = SettleVerdict {
        verdict: "not_yet_settled".into(),
        predicted_rms_norm: Some(level),
        reference_rms_norm: reference,
        window_median_norm: Some(med),
        window_rms_norm: Some(w),
        window_steps: n,
        reason: String::new(),
    };
    let within = |x: f64| x.is_finite() && x <= VERDICT_FACTOR * level;
    if !within(med) {
        v.reason = format!(
            "the last {n} states have median norm {med:.3e}, more than {VERDICT_FACTOR}x the predicted steady-state RMS {level:.3e}: the plant has not come down to its noise level"
        );
        return v;
    }
    if !within(end) {
        v.reason = format!(
            "the last {n} states have median norm {med:.3e}, but the last {VERDICT_TAIL_MIN} have {end:.3e}, more than {VERDICT_FACTOR}x the predicted steady-state RMS {level:.3e}: the state has not come back down from a transient at the end (a stall of the loop? see the deadline misses)"
        );
        return v;
    }
    if let Some(at) = fractions.iter().position(|f| f.is_nan() || *f >= 1.0) {
        v.verdict = "not_settled".into();
        v.reason = format!(
            "post-switch state {at} crossed a state limit the plant declared ({:.2}x of it): the learned gain did not keep the plant inside its limits",
            fractions[at]
        );
        return v;
    }
    let half = crate::learn::EPISODE_LIMIT_FRACTION;
    let window_fractions = fractions.get(after.len() - n..).unwrap_or(&[]);
    let inside_limits = !window_fractions.is_empty()
        && window_fractions.len() == n
        && window_fractions.iter().all(|f| *f <= half);
    let reference = reference.filter(|r| r.is_finite() && *r > 0.0);
    // Back at the plant's own level before exploration (None: not seen).
    let near_reference =
        reference.map(|r| med <= REFERENCE_FACTOR * r && end <= REFERENCE_FACTOR * r);
    if inside_limits && near_reference != Some(true) {
        let worst = window_fractions.iter().copied().fold(0.0, f64::max);
        v.verdict = "settled".into();
        v.reason = format!(
            "the last {n} states have median norm {med:.3e}, within {VERDICT_FACTOR}x of the predicted steady-state RMS {level:.3e}, and stayed within {:.0} % of every state limit the plant declared (at most {:.0} %), none crossed after the switch",
            half * 100.0,
            worst * 100.0
        );
        return v;
    }
    let Some(reference) = reference else {
        v.verdict = "unknown".into();
        v.reason = format!(
            "the last {n} states have median norm {med:.3e}, within {VERDICT_FACTOR}x of the level the fit predicts ({level:.3e}), but no state before exploration was seen to tell the plant's own level (a fit alone cannot vouch for itself)"
        );
        return v;
    };
    if near_reference == Some(false) {
        v.verdict = "not_settled".into();
        v.reason = format!(
            "the last {n} states have median norm {med:.3e} (the last {VERDICT_TAIL_MIN}: {end:.3e}), more than {REFERENCE_FACTOR}x the plant's own level before exploration (RMS {reference:.3e}){}: the plant did not come back to where it started, whatever the fit predicts",
            if fractions.is_empty() {
                String::new()
            } else {
                format!(
                    " and not within {:.0} % of its state limits all through the window",
                    half * 100.0
                )
            }
        );
        return v;
    }
    v.verdict = "settled".into();
    v.reason = if w <= VERDICT_FACTOR * level {
        format!(
            "the last {n} states have median norm {med:.3e} (RMS {w:.3e}), within {VERDICT_FACTOR}x of the predicted steady-state RMS {level:.3e} and {REFERENCE_FACTOR}x of the level before exploration {reference:.3e}"
        )
    } else {
        format!(
            "the last {n} states have median norm {med:.3e}, within {VERDICT_FACTOR}x of the predicted steady-state RMS {level:.3e} and {REFERENCE_FACTOR}x of the level before exploration {reference:.3e}; their RMS {w:.3e} is higher: a transient inside the window that has decayed since (a stall of the loop? see the deadline misses)"
        )
    };
    v
}

/// The verdict on a run the plant ended itself (`reason`): never settled.
pub fn terminated(after: &[f64], reason: &str) -> SettleVerdict {
    SettleVerdict {
        verdict: "not_settled".into(),
        window_steps: after.len(),
        reason: format!("the plant terminated the run: {reason}"),
        ..SettleVerdict::default()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_distr::{Distribution, StandardNormal};

    #[test]
    fn the_stationary_level_matches_the_closed_form_and_a_long_simulation() {
        // Scalar: E x^2 = v / (1 - a^2).
        let a = DMatrix::from_element(1, 1, 0.8);
        let l = stationary_rms(&a, 2.0).unwrap();
        assert!((l - (2.0_f64 / (1.0 - 0.64)).sqrt()).abs() < 1e-12, "{l}");
        // A 3-state closed loop: the level of a long simulation.
        let a = DMatrix::from_row_slice(3, 3, &[0.5, 0.3, 0.0, -0.2, 0.4, 0.1, 0.0, 0.2, 0.6]);
        let level = stationary_rms(&a, 0.25).unwrap();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        let mut x = nalgebra::DVector::<f64>::zeros(3);
        let (mut sq, mut n) = (0.0, 0);
        for t in 0..200_000 {
            let w = nalgebra::DVector::from_fn(3, |_, _| {
                0.5 * <StandardNormal as Distribution<f64>>::sample(&StandardNormal, &mut rng)
            });
            x = &a * x + w;
            if t > 100 {
                sq += x.norm_squared();
                n += 1;
            }
        }
        let sim = (sq / n as f64).sqrt();
        assert!(
            (sim / level - 1.0).abs() < 0.02,
            "sim {sim}, Lyapunov {level}"
        );
        // Unstable or bad input: no level.
        assert!(stationary_rms(&DMatrix::from_element(1, 1, 1.01), 1.0).is_none());
        assert!(stationary_rms(&DMatrix::from_element(1, 1, 0.5), f64::NAN).is_none());
    }

    #[test]
    fn a_state_still_far_above_the_noise_level_is_not_settled() {
        // The case: a stop 89 steps after the switch at 7e16.
        let after: Vec<f64> = (0..89).map(|i| 7e16 * 0.99_f64.powi(i)).collect();
        let v = verdict(&after, Some(1.7), Some(1.0), &[]);
        assert_eq!(v.verdict, "not_yet_settled", "{v:?}");
        assert!(v.reason.contains("noise level"), "{}", v.reason);
        // Too few steps to tell, whatever the level.
        let v = verdict(&[1.0; 10], Some(1.0), Some(1.0), &[]);
        assert_eq!(v.verdict, "not_yet_settled");
        assert!(v.reason.contains("--settle-steps"), "{}", v.reason);
        // No prediction: unknown, never settled.
        let v = verdict(&[1.0; 100], None, Some(1.0), &[]);
        assert_eq!(v.verdict, "unknown");
        assert!(!v.settled());
    }

    #[test]
    fn a_decay_down_to_the_noise_level_is_settled() {
        let a = DMatrix::from_element(1, 1, 0.5);
        let level = stationary_rms(&a, 1.0).unwrap();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(9);
        let mut x = 1e6;
        let mut after = Vec::new();
        for _ in 0..200 {
            let w: f64 = StandardNormal.sample(&mut rng);
            x = 0.5 * x + w;
            after.push(f64::abs(x));
        }
        let v = verdict(&after, Some(level), Some(1.0), &[]);
        assert!(v.settled(), "{v:?}");
        assert_eq!(v.window_steps, 50);
    }

    /// Post-switch norms of `x(t+1) = 0.8 x(t) + w(t)` (level 1), with the
    /// steps in `open` growing 1.3x each (the plant without its input,
    /// as in a stall of the loop) and `hold` at 10x the level.
    fn disturbed(n: usize, open: std::ops::Range<usize>, hold: std::ops::Range<usize>) -> Vec<f64> {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(4);
        let mut x: f64 = 0.0;
        (0..n)
            .map(|t| {
                let w: f64 = StandardNormal.sample(&mut rng);
                x = if open.contains(&t) {
                    1.3 * x
                } else {
                    0.8 * x + 0.6 * w
                };
                if hold.contains(&t) {
                    x = 10.0;
                }
                x.abs()
            })
            .collect()
    }

    #[test]
    fn a_stall_inside_the_window_leaves_a_settled_state_settled_and_says_so() {
        // 25 steps without input in the last quarter: the state grows
        // ~700x and comes back; the median sees the noise level.
        let after = disturbed(1600, 1450..1475, 0..0);
        let v = verdict(&after, Some(1.0), Some(1.0), &[]);
        assert!(v.settled(), "{v:?}");
        assert!(v.window_rms_norm.unwrap() > 3.0, "{v:?}");
        assert!(v.reason.contains("transient"), "{}", v.reason);
        // Undisturbed: median and RMS agree, no transient named.
        let v = verdict(&disturbed(1600, 0..0, 0..0), Some(1.0), Some(1.0), &[]);
        assert!(v.settled() && !v.reason.contains("transient"), "{v:?}");
        // Held at 10x the level over most of the window: not settled.
        let v = verdict(
            &disturbed(1600, 0..0, 1300..1600),
            Some(1.0),
            Some(1.0),
            &[],
        );
        assert_eq!(v.verdict, "not_yet_settled", "{v:?}");
        assert!(v.window_median_norm.unwrap() >= 10.0, "{v:?}");
        // A stall at the very end: the state has not come back down.
        let v = verdict(
            &disturbed(1600, 1570..1590, 0..0),
            Some(1.0),
            Some(1.0),
            &[],
        );
        assert_eq!(v.verdict, "not_yet_settled", "{v:?}");
        assert!(v.reason.contains("at the end"), "{}", v.reason);
    }

    #[test]
    fn a_fallen_plant_is_never_settled_whatever_the_fit_predicts() {
        // The cart-pole: it started near 0.01 and lies on its stop
        // at 1.67 rad; a bad fit predicts a level of 100, which it passes.
        let lying: Vec<f64> = (0..400).map(|i| 1.67 + 1e-3 * (i % 3) as f64).collect();
        let v = verdict(&lying, Some(100.0), Some(0.012), &[]);
        assert_eq!(v.verdict, "not_settled", "{v:?}");
        assert!(v.reason.contains("where it started"), "{}", v.reason);
        assert!(!v.settled());
        // The same states without a reference: unknown, never settled.
        let v = verdict(&lying, Some(100.0), None, &[]);
        assert_eq!(v.verdict, "unknown", "{v:?}");
        // Held up at its starting level: settled.
        let up = disturbed(400, 0..0, 0..0);
        let v = verdict(&up, Some(1.0), Some(0.8), &[]);
        assert!(v.settled(), "{v:?}");
        // With state limits: held at an offset 30x its starting level
        // but inside half of every limit, settled; the fallen one, past
        // its limit, not.
        let offset = vec![0.3; 400];
        let v = verdict(&offset, Some(0.2), Some(0.01), &[0.3; 400]);
        assert!(v.settled(), "{v:?}");
        assert!(v.reason.contains("state limit"), "{}", v.reason);
        let v = verdict(&offset, Some(0.2), Some(0.01), &[0.6; 400]);
        assert_eq!(v.verdict, "not_settled", "{v:?}");
        let v = verdict(&lying, Some(100.0), Some(0.012), &[8.35; 400]);
        assert_eq!(v.verdict, "not_settled", "{v:?}");
        assert!(v.reason.contains("crossed a state limit"), "{}", v.reason);
        let mut once = vec![0.3; 400];
        once[10] = 1.2;
        let v = verdict(&offset, Some(0.2), Some(0.01), &once);
        assert_eq!(
            v.verdict, "not_settled",
            "a limit crossed after the switch: {v:?}"
        );
        // A run the plant terminated: never settled.
        let v = terminated(&up, "state coordinate 1 crossed its limit");
        assert_eq!(v.verdict, "not_settled");
        assert!(v.reason.contains("coordinate 1"), "{}", v.reason);
    }

    #[test]
    fn metrics_take_the_tail_and_the_first_step_below_three_times_it() {
        let explo = [3.0, 4.0];
        let after: Vec<f64> = (0..40).map(|i| if i < 5 { 100.0 } else { 1.0 }).collect();
        let m = settle_metrics(&explo, &after);
        assert_eq!(m.norm_at_switch, Some(100.0));
        assert!((m.exploration_rms_norm.unwrap() - 12.5_f64.sqrt()).abs() < 1e-12);
        assert_eq!(m.settled_rms_norm, Some(1.0));
        assert_eq!(m.steps_to_settle, Some(5));
        assert_eq!(settle_metrics(&[], &[]), SettleMetrics::default());
    }
}
