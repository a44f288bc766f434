//! The bounded learner against the simulated paper plant.
use super::*;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use crate::algorithm::{LearnerConfig, Method, min_episodes};
use crate::math::scaled::ScaledVec;
use crate::math::spectral_radius;
use crate::sim::SimPlant;
use crate::system::System;

fn cfg(horizon: usize) -> LearnerConfig {
    LearnerConfig {
        method: Method::Sf,
        episodes: 4,
        sigma: 1.0,
        horizon,
        noise_floor: 1.0,
    }
}

/// Drives a learner against the simulated paper plant; returns the
/// learner, the largest log2 ||x|| and the kinds of gains applied, in order.
fn drive(strategy: Strategy, horizon: usize, seed: u64) -> (BoundedLearner, f64, Vec<GainKind>) {
    let sys = System::paper();
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut l = BoundedLearner::new(cfg(horizon), strategy, &sys.q, &sys.r, &mut rng).unwrap();
    let mut plant = SimPlant::new(&sys);
    let mut id = l.current();
    let mut d = plant.closed_loop(l.gain(id).unwrap());
    let mut prev = plant.state().clone();
    let mut peak = f64::NEG_INFINITY;
    let mut kinds = vec![l.gains()[id].kind];
    for t in 0..(3 * horizon) as u64 {
        plant.step_closed_loop(&d, &mut rng);
        let next = plant.state().clone();
        peak = peak.max(next.log2_norm());
        if let Decision::Apply(new) = l.observe(t, &prev, id, &next) {
            id = new;
            d = plant.closed_loop(l.gain(id).unwrap());
            kinds.push(l.gains()[id].kind);
        }
        prev = next;
        if l.is_done() {
            break;
        }
    }
    (l, peak, kinds)
}

#[test]
fn exploration_gains_drawn_with_an_estimate_are_predicted_to_reach_the_bound() {
    let sys = System::paper();
    let s = Strategy {
        commit: Commit::Schedule,
        ..Strategy::safe()
    };
    let mut checked = 0;
    let mut redrawn = 0;
    for seed in 0..20 {
        let cfg = LearnerConfig {
            method: Method::Sp,
            ..cfg(50)
        };
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut l = BoundedLearner::new(cfg, s, &sys.q, &sys.r, &mut rng).unwrap();
        // Episode cap 12 rows: from 3 sqrt(3) to 1e3 is a factor of 1.55
        // per step.
        let floor = l.growth_floor();
        assert!((floor - (1e3 / (3.0 * 3f64.sqrt())).powf(1.0 / 12.0)).abs() < 1e-12);
        let mut plant = SimPlant::new(&sys);
        let mut id = l.current();
        let mut d = plant.closed_loop(l.gain(id).unwrap());
        let mut prev = plant.state().clone();
        for t in 0..150u64 {
            plant.step_closed_loop(&d, &mut rng);
            let next = plant.state().clone();
            let slow_before = l.counts().slow_draws;
            if let Decision::Apply(new) = l.observe(t, &prev, id, &next) {
                id = new;
                d = plant.closed_loop(l.gain(id).unwrap());
                let slow = l.counts().slow_draws - slow_before;
                redrawn += slow;
                if l.gains()[id].kind == GainKind::Exploration
                    && l.counts().episodes >= min_episodes(3, 3)
                    && slow < MAX_SLOW_DRAWS
                {
                    // The draw was made from exactly this fit.
                    let (th, _) = l.fit().unwrap();
                    let g = l.gain(id).unwrap();
                    let rho = spectral_radius(&(th.columns(0, 3) + th.columns(3, 3) * g)).unwrap();
                    assert!(rho >= floor, "seed {seed}: rho {rho} < {floor}");
                    checked += 1;
                }
            }
            prev = next;
            if l.is_done() {
                break;
            }
        }
        assert_eq!(l.phase(), Phase::Learned, "seed {seed}");
    }
    assert!(checked >= 20, "{checked} draws checked");
    assert!(redrawn > 0, "some SP draws were too slow and redrawn");
}

#[test]
fn bounded_exploration_respects_its_bound_and_recovers() {
    let s = Strategy {
        commit: Commit::Schedule,
        ..Strategy::safe()
    };
    for seed in 0..20 {
        let (l, peak, kinds) = drive(s, 50, seed);
        assert_eq!(l.phase(), Phase::Learned, "seed {seed}: {:?}", l.failure());
        assert!(
            kinds.contains(&GainKind::Recovery),
            "seed {seed}: {kinds:?}"
        );
        // An episode ends on its first row past the bound; one growth
        // step past 1e3 (here a factor below 1e3) is the worst case.
        assert!(peak < (1e6f64).log2(), "seed {seed}: peak 2^{peak}");
        // Schedule: k episodes, or the budget T ran out first.
        let c = l.commitment().unwrap();
        assert!(l.counts().episodes >= 4 || c.step + 1 >= 50, "seed {seed}");
    }
}

#[test]
fn the_first_episodes_use_the_lower_bound() {
    let l = BoundedLearner::new(
        cfg(50),
        Strategy::safe(),
        &System::paper().q,
        &System::paper().r,
        &mut ChaCha8Rng::seed_from_u64(1),
    )
    .unwrap();
    // p = r = 3: 1 + ceil(r/p) = 2 episodes before recovery: P^(1/2).
    assert!((l.bound_log2() - (1e3f64).sqrt().log2()).abs() < 1e-12);
}

#[test]
fn a_failed_fit_never_leaves_a_random_gain_applied() {
    // T = 8 with k = 4: far too short to identify theta.
    let s = Strategy {
        commit: Commit::Schedule,
        estimator: Estimator::TwoStage,
        ..Strategy::safe()
    };
    for seed in 0..40 {
        let (l, _, kinds) = drive(s, 8, seed);
        let last = *kinds.last().unwrap();
        assert!(l.is_done(), "seed {seed}");
        assert_ne!(last, GainKind::Exploration, "seed {seed}: {kinds:?}");
        if l.phase() == Phase::FitFailed {
            assert_eq!(last, GainKind::Safe);
            let safe = l.gain(l.current()).unwrap();
            let is_recovery = l
                .gains()
                .iter()
                .any(|g| g.kind == GainKind::Recovery && g.gain == *safe);
            assert!(is_recovery || safe.iter().all(|v| *v == 0.0));
            assert!(l.failure().is_some());
        }
        assert!(l.counts().extensions > 0 || l.phase() == Phase::Learned);
    }
}

#[test]
fn data_that_cannot_identify_theta_fails_the_commit_and_never_leaves_a_random_gain() {
    // A state that never moves spans one direction: no fit can succeed.
    let sys = System::paper();
    let mut rng = ChaCha8Rng::seed_from_u64(2);
    let mut l = BoundedLearner::new(cfg(8), Strategy::safe(), &sys.q, &sys.r, &mut rng).unwrap();
    let x = ScaledVec::from_plain(&[1.0, 0.0, 0.0]);
    let mut t = 0;
    while !l.is_done() && t < 100 {
        let _ = l.observe(t, &x, l.current(), &x);
        t += 1;
    }
    assert_eq!(l.phase(), Phase::FitFailed);
    // Explored on past T = 8 (extensions), then gave up at 2 T.
    assert_eq!(t, 16);
    assert!(l.counts().extensions > 0);
    let g = &l.gains()[l.current()];
    assert_eq!(g.kind, GainKind::Safe);
    // The safe gain is the last recovery gain (the LQR gain of the
    // prior-held fit the recoveries used), or zero without one; never an
    // exploration gain.
    let last_recovery = l
        .gains()
        .iter()
        .rev()
        .find(|g| g.kind == GainKind::Recovery);
    match last_recovery {
        Some(r) => assert_eq!(g.gain, r.gain),
        None => assert!(g.gain.iter().all(|v| *v == 0.0)),
    }
    assert!(l.failure().unwrap().contains("rows") || l.failure().unwrap().contains("span"));
}

#[test]
fn the_confident_commit_reports_its_confidence() {
    let (l, _, _) = drive(Strategy::safe(), 50, 3);
    let c = l.commitment().expect("committed");
    let q = c.confidence_rho.expect("pooled: a confidence figure");
    assert_eq!(c.confident, q < 0.95);
    assert!(c.step < 50);
}

#[test]
fn a_recovery_whose_state_grows_refits_with_the_recovery_data() {
    // Feed a learner synthetic data: two exploration episodes, then a
    // recovery during which the state doubles: the learner refits and
    // issues a new recovery gain whose fit includes the recovery rows.
    let sys = System::paper();
    let s = Strategy {
        commit: Commit::Schedule,
        ..Strategy::safe()
    };
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    let mut l = BoundedLearner::new(cfg(400), s, &sys.q, &sys.r, &mut rng).unwrap();
    let mut plant = SimPlant::new(&sys);
    let mut id = l.current();
    let mut d = plant.closed_loop(l.gain(id).unwrap());
    let mut prev = plant.state().clone();
    let mut t = 0;
    while l.phase() != Phase::Recovering {
        plant.step_closed_loop(&d, &mut rng);
        let next = plant.state().clone();
        if let Decision::Apply(new) = l.observe(t, &prev, id, &next) {
            id = new;
            d = plant.closed_loop(l.gain(id).unwrap());
        }
        prev = next;
        t += 1;
    }
    let rows_before = l.rows();
    let rec = l.current();
    // Two rows under the recovery gain, the second twice the first's norm.
    let x1 = ScaledVec::from_plain(&[100.0, 0.0, 0.0]);
    let x2 = ScaledVec::from_plain(&[0.0, 100.0, 0.0]);
    let x3 = ScaledVec::from_plain(&[0.0, 0.0, 400.0]);
    assert_eq!(l.observe(t, &prev, rec, &x1), Decision::Keep);
    assert_eq!(l.observe(t + 1, &x1, rec, &x2), Decision::Keep);
    let d = l.observe(t + 2, &x2, rec, &x3);
    assert_eq!(d, Decision::Apply(rec + 1));
    assert_eq!(l.gains()[rec + 1].kind, GainKind::Recovery);
    assert_eq!(l.counts().refits, 1);
    assert_eq!(l.rows(), rows_before + 3);
    assert_ne!(l.gains()[rec + 1].gain, l.gains()[rec].gain);
}

#[test]
fn a_recovery_that_hovers_above_its_level_is_rejudged_after_2_p_plus_r_rows() {
    // A recovery gain that holds the state (never doubling) but above
    // the recovery level: after 2 (p + r) of its rows the learner
    // refits with them and retries, instead of waiting for the budget.
    let sys = System::paper();
    let s = Strategy {
        commit: Commit::Schedule,
        ..Strategy::safe()
    };
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    let mut l = BoundedLearner::new(cfg(400), s, &sys.q, &sys.r, &mut rng).unwrap();
    let mut plant = SimPlant::new(&sys);
    let mut id = l.current();
    let mut d = plant.closed_loop(l.gain(id).unwrap());
    let mut prev = plant.state().clone();
    let mut t = 0;
    while l.phase() != Phase::Recovering {
        plant.step_closed_loop(&d, &mut rng);
        let next = plant.state().clone();
        if let Decision::Apply(new) = l.observe(t, &prev, id, &next) {
            id = new;
            d = plant.closed_loop(l.gain(id).unwrap());
        }
        prev = next;
        t += 1;
    }
    let rec = l.current();
    let level = l.recovery_level();
    let stall = 2 * (3 + 3);
    // Norms between 10 and 12 times the level, never doubling.
    let hover = |i: usize| {
        let a = 10.0 * level * (1.0 + 0.02 * (i % 10) as f64);
        ScaledVec::from_plain(&[a * 0.6, -a * 0.8, 0.0])
    };
    let mut x = hover(0);
    assert_eq!(l.observe(t, &prev, rec, &x), Decision::Keep);
    for i in 1..stall - 1 {
        let next = hover(i);
        assert_eq!(
            l.observe(t + i as u64, &x, rec, &next),
            Decision::Keep,
            "row {i}"
        );
        x = next;
    }
    let refits = l.counts().refits;
    let d = l.observe(t + stall as u64, &x, rec, &hover(stall));
    assert_eq!(d, Decision::Apply(rec + 1));
    assert_eq!(l.gains()[rec + 1].kind, GainKind::Recovery);
    assert_eq!(l.counts().refits, refits + 1);
    assert_ne!(l.gains()[rec + 1].gain, l.gains()[rec].gain);
}

#[test]
fn rows_under_a_previous_gain_are_fitted_but_do_not_decide() {
    let sys = System::paper();
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let mut l = BoundedLearner::new(cfg(50), Strategy::safe(), &sys.q, &sys.r, &mut rng).unwrap();
    let big = ScaledVec::from_plain(&[1e9, 0.0, 0.0]);
    let small = ScaledVec::from_plain(&[1.0, 0.0, 0.0]);
    // Gain 0 is current: 4 rows past the bound end the episode.
    for t in 0..3 {
        assert_eq!(l.observe(t, &small, 0, &big), Decision::Keep);
    }
    assert!(matches!(l.observe(3, &small, 0, &big), Decision::Apply(1)));
    // Late rows under gain 0 (the new gain not applied yet): fitted, no decision.
    let rows = l.rows();
    for t in 4..20 {
        assert_eq!(l.observe(t, &small, 0, &big), Decision::Keep);
    }
    assert_eq!(l.rows(), rows + 16);
    assert_eq!(l.phase(), Phase::Exploring { episode: 1 });
    // An id never issued is not fitted.
    assert_eq!(l.observe(20, &small, 99, &big), Decision::Keep);
    assert_eq!(l.counts().unknown_gain, 1);
}

#[test]
fn strategies_parse_and_invalid_combinations_are_refused() {
    assert_eq!("bounded".parse::<Exploration>(), Ok(Exploration::Bounded));
    assert_eq!("two-stage".parse::<Estimator>(), Ok(Estimator::TwoStage));
    let e = "fast".parse::<Commit>().unwrap_err();
    assert!(e.contains("`schedule` or `confidence`"), "{e}");
    let bad = Strategy {
        exploration: Exploration::Paper,
        ..Strategy::safe()
    };
    assert!(bad.validate().unwrap_err().to_string().contains("bounded"));
    assert!(Strategy::safe().validate().is_ok());
    assert!(Strategy::paper().validate().is_ok());
}

/// A scalar unstable plant `x(t+1) = 1.3 x + u + w` (w ~ N(0, 0.01^2))
/// under the learner's gains with the dither the controller would add;
/// returns the learner and the largest |x| seen while exploring.
fn drive_limited(limits: Limits, steps: u64, seed: u64) -> (BoundedLearner, f64) {
    let q = DMatrix::from_element(1, 1, 1.0);
    let r = DMatrix::from_element(1, 1, 1.0);
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let c = LearnerConfig {
        episodes: 2,
        noise_floor: 0.01,
        ..cfg(200)
    };
    let mut l = BoundedLearner::new(c, Strategy::safe(), &q, &r, &mut rng).unwrap();
    l.set_limits(limits).unwrap();
    l.set_lookahead(2);
    let mut x = 0.01;
    let mut id = l.current();
    let mut peak: f64 = 0.0;
    for t in 0..steps {
        let g = &l.gains()[id];
        let d = crate::protocol::dither(&g.dither_std, id as u64, t)
            .next()
            .unwrap_or(0.0);
        let mut u = g.gain[(0, 0)] * x + d;
        l.limits().clip_input(std::slice::from_mut(&mut u));
        let w: f64 = rand_distr::Distribution::sample(&rand_distr::StandardNormal, &mut rng);
        let next = 1.3 * x + u + 0.01 * w;
        if g.kind == GainKind::Exploration {
            peak = peak.max(next.abs());
        }
        let dv: Vec<f64> = if d != 0.0 { vec![d] } else { vec![] };
        let decision = l.observe_dithered(
            t,
            &ScaledVec::from_plain(&[x]),
            id,
            &dv,
            &ScaledVec::from_plain(&[next]),
        );
        if let Decision::Apply(new) = decision {
            id = new;
        }
        x = next;
        if l.is_done() {
            break;
        }
    }
    (l, peak)
}

#[test]
fn a_state_limit_ends_exploration_before_it_is_crossed() {
    // |x| <= 0.1: the peak bound (1000 x 0.01 = 10) alone would let the
    // state grow a hundredfold past it.
    let limits = Limits {
        state: vec![0.1],
        input: vec![],
    };
    for seed in 0..10 {
        let (l, peak) = drive_limited(limits.clone(), 400, seed);
        assert!(l.counts().limit_stops > 0, "seed {seed}: {:?}", l.counts());
        assert!(peak < 0.1, "seed {seed}: exploration reached |x| = {peak}");
    }
}

#[test]
fn rows_with_a_saturated_input_are_fitted_at_the_limit_and_limits_bring_dither() {
    let q = DMatrix::from_element(1, 1, 1.0);
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let c = LearnerConfig {
        episodes: 2,
        noise_floor: 0.01,
        ..cfg(200)
    };
    let mut l = BoundedLearner::new(c, Strategy::safe(), &q, &q, &mut rng).unwrap();
    l.set_limits(Limits {
        state: vec![],
        input: vec![0.05],
    })
    .unwrap();
    // Every exploration gain carries a dither of a tenth of the limit, and
    // its gain is scaled to the input limit: tiny for a state near the
    // noise level, past the limit at |x| = 1e4.
    let g = l.gains()[0].clone();
    assert_eq!(g.dither_std, vec![DITHER_FRACTION * 0.05]);
    let k = g.gain[(0, 0)];
    assert!(k.abs() < 0.05 / 10.0, "{k}");
    let big = 1e4_f64.max(2.0 * 0.05 / k.abs());
    let (x, y) = (
        ScaledVec::from_plain(&[big]),
        ScaledVec::from_plain(&[0.01]),
    );
    let _ = l.observe_dithered(0, &x, 0, &[0.0], &y);
    assert_eq!(l.counts().saturated, 1, "{:?}", l.counts());
    assert_eq!(l.rows(), 1, "a saturated row is fitted, at the limit");
    assert_eq!(
        l.gains()[0].fit.rows(),
        0,
        "but not in the gain's closed-loop fit: its input was not the gain's"
    );
    // Within the limit: fitted.
    let (x, y) = (
        ScaledVec::from_plain(&[0.01]),
        ScaledVec::from_plain(&[0.013]),
    );
    let _ = l.observe_dithered(1, &x, 0, &[0.001], &y);
    assert_eq!(l.rows(), 2);
    assert_eq!(l.gains()[0].fit.rows(), 1);
}

#[test]
fn the_confidence_margin_leaves_a_quarter_of_the_way_to_instability() {
    let sys = System::paper();
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let l = BoundedLearner::new(cfg(200), Strategy::safe(), &sys.q, &sys.r, &mut rng).unwrap();
    let m = l.strategy().margin;
    assert_eq!(
        l.confidence_margin(0.5),
        m,
        "a fast loop keeps the strategy's margin"
    );
    assert!((l.confidence_margin(0.96) - 0.99).abs() < 1e-12);
    assert_eq!(l.confidence_margin(f64::INFINITY), m);
}

#[test]
fn with_a_dither_exploration_after_the_first_recovery_is_anchored_on_the_fit() {
    // The first episode's gain is the input-scaled random one (|g| ~
    // 0.01: the plant 1.3 + g runs away). Every exploration gain after
    // the first recovery is the fit's LQR gain, which holds the plant,
    // with the dither on top; the commit comes confidently.
    let limits = Limits {
        state: vec![0.5],
        input: vec![1.0],
    };
    let mut seeds_anchored = 0;
    let mut dithers = Vec::new();
    for seed in 0..20 {
        let (l, _) = drive_limited(limits.clone(), 400, seed);
        let gains = l.gains();
        assert_eq!(gains[0].kind, GainKind::Exploration);
        assert!((1.3 + gains[0].gain[(0, 0)]).abs() > 1.0, "seed {seed}");
        let first = gains
            .iter()
            .position(|g| g.kind == GainKind::Recovery)
            .expect("a recovery");
        let anchored: Vec<&IssuedGain> = gains[first..]
            .iter()
            .filter(|g| g.kind == GainKind::Exploration)
            .collect();
        // A scalar plant often commits in its first recovery already.
        seeds_anchored += usize::from(!anchored.is_empty());
        for g in anchored {
            let a = 1.3 + g.gain[(0, 0)];
            // Either the first episode's random gain and the recovery
            // gains, far apart, excited the input four times beyond the
            // dither's size and it is off, or it is on, under its ceiling
            // (0.1) and inside the state limit: one standard deviation of
            // its response through the anchored loop within a tenth of
            // the limit (the fit's loop: 25 % leeway against the true one).
            let d = g.dither_std[0];
            let cap = DITHER_STATE_FRACTION * 0.5 * (1.0 - a * a).sqrt();
            assert!(
                d == 0.0 || (d <= 0.1 && d <= 1.25 * cap),
                "seed {seed}: dither {d}, cap {cap}"
            );
            dithers.push(d);
            assert!(
                a.abs() < 1.0,
                "seed {seed}: anchor 1.3 + {} = {a}",
                g.gain[(0, 0)]
            );
        }
        let c = l.commitment().expect("committed");
        assert!(c.confident, "seed {seed}: {c:?}");
    }
    assert!(
        seeds_anchored >= 3,
        "anchored in {seeds_anchored} of 20 seeds"
    );
    assert!(!dithers.is_empty());
}

#[test]
fn the_dither_is_sized_by_the_fit_to_keep_the_state_inside_its_limits() {
    // x' = 0.5 x + u + 0.01 w, limits |x| <= 0.05, |u| <= 1: the dither's
    // ceiling is 0.1, but a dither d moves x by d / sqrt(1 - 0.25) at one
    // standard deviation through this loop, so a tenth of the state limit
    // allows d = 0.005 sqrt(0.75) = 0.00433. Every row comes under one
    // gain: nothing but the dither excites the input, so none of it is
    // taken off.
    let q = DMatrix::from_element(1, 1, 1.0);
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    let c = LearnerConfig {
        noise_floor: 0.01,
        ..cfg(2000)
    };
    let mut l = BoundedLearner::new(c, Strategy::safe(), &q, &q, &mut rng).unwrap();
    l.set_limits(Limits {
        state: vec![0.05],
        input: vec![1.0],
    })
    .unwrap();
    let zero = DMatrix::zeros(1, 1);
    assert_eq!(
        l.dither_for(&zero),
        vec![DITHER_FRACTION],
        "before any fit: the ceiling"
    );
    let g0 = l.gains()[0].gain[(0, 0)];
    let mut x: f64 = 0.0;
    for t in 0..300u64 {
        let d = 0.05 * crate::protocol::dither_normal(7, t, 0);
        let w: f64 = rand_distr::Distribution::sample(&rand_distr::StandardNormal, &mut rng);
        let next = 0.5 * x + g0 * x + d + 0.01 * w;
        let _ = l.observe_dithered(
            t,
            &ScaledVec::from_plain(&[x]),
            0,
            &[d],
            &ScaledVec::from_plain(&[next]),
        );
        x = next;
    }
    let want = DITHER_STATE_FRACTION * 0.05 * 0.75_f64.sqrt();
    let got = l.dither_for(&zero)[0];
    assert!(
        (got - want).abs() < 0.1 * want,
        "dither {got}, the true loop allows {want}"
    );
    // Through a loop that damps harder the same limit allows more.
    let damped = l.dither_for(&DMatrix::from_element(1, 1, -0.5))[0];
    assert!(
        damped > 1.1 * got && damped <= DITHER_FRACTION,
        "{damped} vs {got}"
    );
    // One gain: the gains' variety excited nothing.
    let v = l.gain_variety_excitation().expect("rows")[0];
    assert!(v < 1e-12 * want * want, "{v}");
    // Rows under a second, far different gain: the feedback input now
    // varies apart from the state by far more than the dither would add,
    // and the dither is off.
    let Decision::Apply(id) = l.issue(GainKind::Recovery, DMatrix::from_element(1, 1, -0.45), None)
    else {
        panic!("a gain issued");
    };
    for t in 300..600u64 {
        let w: f64 = rand_distr::Distribution::sample(&rand_distr::StandardNormal, &mut rng);
        let next = 0.05 * x + 0.05 * w;
        let _ = l.observe_dithered(
            t,
            &ScaledVec::from_plain(&[x]),
            id,
            &[],
            &ScaledVec::from_plain(&[next]),
        );
        x = next;
    }
    let v = l.gain_variety_excitation().expect("rows")[0];
    assert!(v > DITHER_OFF_EXCITATION * want * want, "{v} vs {want}");
    assert_eq!(l.dither_for(&zero), vec![0.0]);
}

/// Drives a subspace learner against `sys` (the dither applied as the
/// live controller applies it); returns the learner and the largest
/// log2 ||x|| up to the commit.
fn drive_subspace(sys: &System, horizon: usize, seed: u64) -> (BoundedLearner, f64) {
    let strategy = Strategy {
        exploration: Exploration::Subspace,
        ..Strategy::safe()
    };
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut l = BoundedLearner::new(cfg(horizon), strategy, &sys.q, &sys.r, &mut rng).unwrap();
    let mut plant = SimPlant::new(sys);
    let mut id = l.current();
    let mut d = plant.closed_loop(l.gain(id).unwrap());
    let mut prev = plant.state().clone();
    let mut peak = f64::NEG_INFINITY;
    for t in 0..(3 * horizon) as u64 {
        let dither: Vec<f64> =
            crate::protocol::dither(&l.gains()[id].dither_std, id as u64, t).collect();
        plant.step_closed_loop_plus(&d, &dither, &mut rng);
        let next = plant.state().clone();
        peak = peak.max(next.log2_norm());
        if let Decision::Apply(new) = l.observe_dithered(t, &prev, id, &dither, &next) {
            id = new;
            d = plant.closed_loop(l.gain(id).unwrap());
        }
        prev = next;
        if l.is_done() {
            break;
        }
    }
    (l, peak)
}

#[test]
fn subspace_stabilizes_20_state_plants_on_a_few_unstable_directions() {
    let family = crate::family::RandomFamily {
        n: 20,
        r: 2,
        unstable: 2,
    };
    let mut steps = Vec::new();
    let mut dims = Vec::new();
    for seed in 0..8u64 {
        let sys = family.draw(1000 + seed);
        let (l, peak) = drive_subspace(&sys, 200, seed);
        let c = l
            .commitment()
            .unwrap_or_else(|| panic!("seed {seed}: {:?}", l.failure()));
        let rho = sys.closed_loop_rho(&c.lqr.l).unwrap();
        assert!(rho < 1.0, "seed {seed}: true rho {rho}");
        // The peak stays within two decades of the peak bound (1e3 noise).
        assert!(peak < (1e5f64).log2(), "seed {seed}: peak 2^{peak}");
        // The reduced model, not the full one: far fewer unknowns than
        // p + r = 22 per row.
        dims.push(l.subspace_dim());
        let q = l.subspace_basis();
        assert!((q.transpose() * q - DMatrix::identity(q.ncols(), q.ncols())).amax() < 1e-9);
        // The committed model is the lifted reduced one.
        assert_eq!(c.theta_hat.shape(), (20, 22));
        assert_eq!(c.lqr.l.shape(), (2, 20));
        steps.push(c.step + 1);
    }
    steps.sort();
    assert!(steps[steps.len() / 2] <= 150, "median steps {steps:?}");
    // k_hat starts at the directions the free response showed; refits
    // may grow it up to p (measured: 6 to 20 here).
    assert!(dims.iter().all(|k| (1..=20).contains(k)), "k_hat {dims:?}");
    assert!(dims[0] < 20, "k_hat {dims:?}");
}

#[test]
fn subspace_says_a_plant_whose_unstable_mode_no_input_reaches_is_not_stabilizable() {
    let family = crate::family::RandomFamily {
        n: 12,
        r: 1,
        unstable: 1,
    };
    let mut sys = family.draw(5);
    // Remove B's component along the unstable eigenvector.
    let e = sys.a.clone().symmetric_eigen();
    let i = (0..12).find(|&i| e.eigenvalues[i].abs() > 1.0).unwrap();
    let v = e.eigenvectors.column(i).into_owned();
    sys.b = &sys.b - &v * (v.transpose() * &sys.b);
    let (l, peak) = drive_subspace(&sys, 200, 3);
    assert_eq!(
        l.phase(),
        Phase::FitFailed,
        "{:?}",
        l.commitment().map(|c| c.step)
    );
    let why = l.failure().unwrap();
    assert!(why.contains("not stabilizable"), "{why}");
    assert!(why.contains("add an actuator"), "{why}");
    // The verdict comes while the state is still in f64's comfortable
    // range (measured: 2.5e8; the mode grows at 1.15-1.35 per step while
    // the rows accumulate).
    assert!(peak < (1e9f64).log2(), "peak 2^{peak}");
    // The safe gain applies, never a random one.
    assert_eq!(l.gains()[l.current()].kind, GainKind::Safe);
}

#[test]
fn subspace_takes_the_full_basis_on_small_plants_and_stabilizes_the_paper_system() {
    let sys = System::paper();
    for seed in 0..5 {
        let (l, _) = drive_subspace(&sys, 200, seed);
        assert_eq!(l.subspace_dim(), 3);
        let c = l.commitment().unwrap();
        assert!(sys.closed_loop_rho(&c.lqr.l).unwrap() < 1.0, "seed {seed}");
    }
}

#[test]
fn subspace_never_calls_a_weakly_actuated_small_plant_unstabilizable_from_noise() {
    // examples/systems/random_p2_r1.toml: one weak input (|b| ~ 0.6). A
    // state at the noise level that doubles by chance is no evidence that
    // the input cannot hold the plant: before that was told apart, 10 of
    // 100 sweep replications ended "not stabilizable" at peaks of 6-10
    // noise levels. 30 seeds at T = 50: at most one miss, none a false
    // "not stabilizable".
    let sys = System::from_toml_str(
        "a = [[0.0286, 1.1354], [1.0226, -0.4261]]\nb = [[-0.2980], [-0.5274]]\nq = [[1.0, 0.0], [0.0, 1.0]]\nr = [[1.0]]\n",
    )
    .unwrap();
    let mut stabilized = 0;
    for seed in 0..30 {
        let (l, _) = drive_subspace(&sys, 50, seed);
        assert_ne!(
            l.phase(),
            Phase::FitFailed,
            "seed {seed}: {:?}",
            l.failure()
        );
        if l.commitment()
            .is_some_and(|c| sys.closed_loop_rho(&c.lqr.l).unwrap_or(f64::INFINITY) < 1.0)
        {
            stabilized += 1;
        }
    }
    assert!(stabilized >= 29, "{stabilized} of 30 stabilized");
}

#[test]
fn subspace_needs_the_pooled_fit_and_its_checkpoint_resumes() {
    let s = Strategy {
        exploration: Exploration::Subspace,
        estimator: Estimator::TwoStage,
        commit: Commit::Schedule,
        ..Strategy::paper()
    };
    let e = s.validate().unwrap_err().to_string();
    assert!(e.contains("--estimator pooled"), "{e}");
    assert_eq!("subspace".parse::<Exploration>(), Ok(Exploration::Subspace));
    // A learner stopped mid-run and read back passes the checks and goes
    // on to the same decisions.
    let sys = crate::family::RandomFamily {
        n: 10,
        r: 2,
        unstable: 1,
    }
    .draw(2);
    let strategy = Strategy {
        exploration: Exploration::Subspace,
        ..Strategy::safe()
    };
    let mut rng = ChaCha8Rng::seed_from_u64(9);
    let mut l = BoundedLearner::new(cfg(200), strategy, &sys.q, &sys.r, &mut rng).unwrap();
    let mut plant = SimPlant::new(&sys);
    let mut id = l.current();
    let mut d = plant.closed_loop(l.gain(id).unwrap());
    let mut prev = plant.state().clone();
    let mut copy: Option<BoundedLearner> = None;
    for t in 0..400u64 {
        let dither: Vec<f64> =
            crate::protocol::dither(&l.gains()[id].dither_std, id as u64, t).collect();
        plant.step_closed_loop_plus(&d, &dither, &mut rng);
        let next = plant.state().clone();
        let a = l.observe_dithered(t, &prev, id, &dither, &next);
        if let Some(c) = copy.as_mut() {
            assert_eq!(
                c.observe_dithered(t, &prev, id, &dither, &next),
                a,
                "t = {t}"
            );
        }
        if let Decision::Apply(new) = a {
            id = new;
            d = plant.closed_loop(l.gain(id).unwrap());
        }
        if copy.is_none() && l.subspace_dim() > 0 {
            let text = serde_json::to_string(&l).unwrap();
            let back: BoundedLearner = serde_json::from_str(&text).unwrap();
            back.check_restored(&cfg(200), &strategy, 10, 2).unwrap();
            copy = Some(back);
        }
        prev = next;
        if l.is_done() {
            break;
        }
    }
    assert!(copy.is_some() && l.is_done());
}

#[test]
fn gains_on_the_way_weigh_the_limited_coordinates_by_their_limits() {
    let q = DMatrix::<f64>::identity(4, 4);
    let r = DMatrix::<f64>::identity(1, 1);
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let mut l = BoundedLearner::new(cfg(200), Strategy::safe(), &q, &r, &mut rng).unwrap();
    assert_eq!(
        l.safety_cost(),
        (q.clone(), r.clone()),
        "no limits: the learned gain's cost"
    );
    l.set_limits(Limits {
        state: vec![1.0, 0.2, 0.0, 0.0],
        input: vec![3.0],
    })
    .unwrap();
    let (qs, rs) = l.safety_cost();
    let diag: Vec<f64> = qs.diagonal().iter().copied().collect();
    assert!((diag[1] - 25.0).abs() < 1e-12, "{diag:?}");
    assert_eq!((diag[0], diag[2], diag[3]), (1.0, 1.0, 1.0), "{diag:?}");
    assert!((rs[(0, 0)] - 1.0 / 9.0).abs() < 1e-12);
    assert_eq!(qs.sum() - qs.diagonal().sum(), 0.0, "still diagonal");
}
