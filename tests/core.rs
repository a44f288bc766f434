//! The numerical core against the paper and against known answers.

use nalgebra::DMatrix;
use proptest::prelude::*;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};

use stabilizer::algorithm::{AlgorithmError, Learner, LearnerConfig, Method};
use stabilizer::math::dare::{DareError, solve_dare};
use stabilizer::math::lstsq::OnlineLs;
use stabilizer::math::scaled::ScaledVec;
use stabilizer::math::spectral_radius;
use stabilizer::sim::SimPlant;
use stabilizer::sweep::{SweepConfig, run_sweep};
use stabilizer::system::System;

mod support;

/// The paper prints K, L and rho to two digits from unrounded inputs:
/// ours, rounded to the printed digits, must be within 0.01 of each.
fn assert_printed(name: &str, ours: f64, printed: f64) {
    let rounded = (ours * 100.0).round() / 100.0;
    assert!(
        (rounded - printed).abs() <= 0.01 + 1e-9,
        "{name}: ours {ours:.4} (printed digits {rounded:.2}) vs paper {printed}"
    );
}

#[test]
fn paper_riccati_solution_gain_and_spectral_radius() {
    let s = System::paper();
    let sol = solve_dare(&s.a, &s.b, &s.q, &s.r).expect("the paper's system is stabilizable");
    let k_paper = [[2.83, 0.0, -0.87], [0.0, 2.20, -0.32], [-0.87, -0.32, 7.31]];
    let l_paper = [
        [0.45, -0.19, 0.5],
        [-0.62, 0.35, -0.04],
        [0.13, 0.06, -0.77],
    ];
    for i in 0..3 {
        for j in 0..3 {
            assert_printed(&format!("K[{i}][{j}]"), sol.k[(i, j)], k_paper[i][j]);
            assert_printed(&format!("L[{i}][{j}]"), sol.l[(i, j)], l_paper[i][j]);
        }
    }
    assert_printed("rho", sol.closed_loop_rho, 0.51);
    let rho = spectral_radius(&(&s.a + &s.b * &sol.l)).unwrap();
    assert!((rho - sol.closed_loop_rho).abs() < 1e-12);
    // And the open loop is indeed unstable.
    assert!(spectral_radius(&s.a).unwrap() > 1.0);
}

fn random_matrix(rng: &mut ChaCha8Rng, rows: usize, cols: usize, scale: f64) -> DMatrix<f64> {
    DMatrix::from_fn(rows, cols, |_, _| {
        let z: f64 = StandardNormal.sample(rng);
        scale * z
    })
}

/// A random stabilizable system: A with spectral radius `rho_a`, random B,
/// Q = I + W W' / p, R = I + V V' / r.
fn random_system(
    seed: u64,
    p: usize,
    r: usize,
    rho_a: f64,
) -> (DMatrix<f64>, DMatrix<f64>, DMatrix<f64>, DMatrix<f64>) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut a = random_matrix(&mut rng, p, p, 1.0);
    let rho = spectral_radius(&a).unwrap().max(1e-9);
    a *= rho_a / rho;
    let b = random_matrix(&mut rng, p, r, 1.0);
    let w = random_matrix(&mut rng, p, p, 1.0);
    let v = random_matrix(&mut rng, r, r, 1.0);
    let q = DMatrix::identity(p, p) + &w * w.transpose() / p as f64;
    let rr = DMatrix::identity(r, r) + &v * v.transpose() / r as f64;
    (a, b, q, rr)
}

proptest! {
    #![proptest_config(support::props::config(200))]

    /// (a) and (c): the stabilizing solution with relative residual <= 1e-10
    /// (or the problem's rounding level, if higher) on random stabilizable
    /// systems up to p = r = 20.
    #[test]
    fn dare_residual_and_stabilizing_on_random_systems(seed in any::<u64>(), p in 1usize..=20, rho_a in 0.3f64..1.8) {
        let (a, b, q, r) = random_system(seed, p, p, rho_a);
        let sol = solve_dare(&a, &b, &q, &r).expect("random system with p = r is stabilizable");
        // Independent residual check.
        let s = b.transpose() * &sol.k * &b + &r;
        let gain = -s.clone().lu().solve(&(b.transpose() * &sol.k * &a)).unwrap();
        let res = &q + a.transpose() * &sol.k * &a + a.transpose() * &sol.k * &b * &gain - &sol.k;
        let rel = res.norm() / sol.k.norm();
        support::props::track_worst("independent residual (p = r)", rel, || format!("seed = {seed}, p = {p}, rho_a = {rho_a:?}"));
        support::props::track_worst("solver residual / rounding level (p = r)", sol.residual / sol.residual_floor, || format!("seed = {seed}, p = {p}, rho_a = {rho_a:?}"));
        prop_assert!(rel <= 1e-10_f64.max(sol.residual_floor), "relative residual {rel:e}, rounding level {:e}", sol.residual_floor);
        prop_assert!((&gain - &sol.l).amax() <= 1e-8 * (1.0 + gain.amax()));
        let rho = spectral_radius(&(&a + &b * &sol.l)).unwrap();
        prop_assert!(rho < 1.0, "closed loop rho {rho}");
        prop_assert!((rho - sol.closed_loop_rho).abs() < 1e-9);
        // K is symmetric positive definite.
        prop_assert!((&sol.k - sol.k.transpose()).amax() <= 1e-12 * sol.k.amax());
        prop_assert!(sol.k.clone().cholesky().is_some());
    }

    /// Fewer inputs than states: still the stabilizing solution.
    #[test]
    fn dare_with_fewer_inputs(seed in any::<u64>(), p in 2usize..=10, r in 1usize..=3, rho_a in 0.3f64..1.5) {
        let (a, b, q, rr) = random_system(seed, p, r.min(p), rho_a);
        let sol = solve_dare(&a, &b, &q, &rr).expect("random (A, B) is controllable almost surely");
        let case = || format!("seed = {seed}, p = {p}, r = {r}, rho_a = {rho_a:?}");
        support::props::track_worst("solver residual (r <= p)", sol.residual, case);
        support::props::track_worst("solver residual / rounding level (r <= p)", sol.residual / sol.residual_floor, case);
        // 1e-10, or the problem's own rounding level where a strongly
        // non-normal closed loop puts that higher (single-input systems
        // with p around 10 reach ||A + B L|| of 1e3-1e4).
        prop_assert!(
            sol.residual <= 1e-10_f64.max(sol.residual_floor),
            "residual {:e}, rounding level {:e}, condition {:e}",
            sol.residual, sol.residual_floor, sol.condition
        );
        prop_assert!(sol.closed_loop_rho < 1.0);
    }
}

/// The case that failed `dare_with_fewer_inputs` at random (residual 1.03e-9
/// from the doubling alone): refined, it is at the rounding level.
#[test]
fn dare_refines_the_single_input_case_that_once_failed() {
    let (a, b, q, rr) = random_system(10100451456635347710, 8, 1, 1.3772502805013198);
    let sol = solve_dare(&a, &b, &q, &rr).expect("controllable");
    assert!(sol.residual <= 1e-10, "residual {:e}", sol.residual);
    assert!(
        sol.residual <= 100.0 * sol.residual_floor,
        "residual {:e} vs rounding level {:e}",
        sol.residual,
        sol.residual_floor
    );
    assert!(sol.closed_loop_rho < 1.0);
    assert!(sol.condition.is_finite() && sol.condition >= 1.0);
}

#[test]
fn dare_refuses_systems_without_stabilizing_solution() {
    // An unstable mode the input cannot reach, in a larger system.
    let (mut a, mut b, q, r) = random_system(11, 6, 2, 0.8);
    for j in 0..6 {
        a[(5, j)] = 0.0;
        a[(j, 5)] = 0.0;
    }
    a[(5, 5)] = 1.3;
    for j in 0..2 {
        b[(5, j)] = 0.0;
    }
    let err = solve_dare(&a, &b, &q, &r).expect_err("unstabilizable");
    assert!(
        matches!(
            err,
            DareError::Breakdown { .. }
                | DareError::NoConvergence { .. }
                | DareError::NotStabilizing { .. }
        ),
        "{err:?}"
    );
    // A mode exactly on the unit circle that the input cannot move.
    a[(5, 5)] = 1.0;
    assert!(solve_dare(&a, &b, &q, &r).is_err());
    a[(5, 5)] = -1.0;
    assert!(solve_dare(&a, &b, &q, &r).is_err());
    // Complex pair on the unit circle (rotation), uncontrollable.
    let a2 = DMatrix::from_row_slice(3, 3, &[0.5, 0.0, 0.0, 0.0, 0.0, -1.0, 0.0, 1.0, 0.0]);
    let b2 = DMatrix::from_row_slice(3, 1, &[1.0, 0.0, 0.0]);
    assert!(solve_dare(&a2, &b2, &DMatrix::identity(3, 3), &DMatrix::identity(1, 1)).is_err());
}

#[test]
fn identification_recovers_a_known_closed_loop_matrix() {
    // Long trajectory of a stable closed loop x(t+1) = D x(t) + w(t).
    let d = DMatrix::from_row_slice(3, 3, &[0.5, 0.2, -0.1, -0.3, 0.4, 0.25, 0.1, -0.2, 0.6]);
    let sys = System {
        a: d.clone(),
        b: DMatrix::zeros(3, 1),
        q: DMatrix::identity(3, 3),
        r: DMatrix::identity(1, 1),
        noise_std: 1.0,
        x0: nalgebra::DVector::zeros(3),
        mult_noise: 0.0,
    };
    let mut plant = SimPlant::new(&sys);
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let dm = plant.closed_loop(&DMatrix::zeros(1, 3));
    let mut ls = OnlineLs::new(3, 3);
    let mut prev = plant.state().clone();
    for _ in 0..20_000 {
        plant.step_closed_loop(&dm, &mut rng);
        let next = plant.state().clone();
        ls.add_row(prev.mantissa(), next.mantissa(), 0).unwrap();
        prev = next;
    }
    let est = ls.solve().unwrap();
    // Standard error ~ 1/sqrt(20000 * var(x)) ~ 0.006.
    assert!((&est - &d).amax() < 0.03, "estimate {est} vs {d}");
    let var = ls.residual_variance().unwrap();
    assert!((var - 1.0).abs() < 0.05, "noise variance {var}");
}

#[test]
fn simulation_of_an_explosive_closed_loop_stays_finite_beyond_f64_range() {
    // rho = 3: the state grows by ~1e477 over 1000 steps, far beyond f64.
    let d = DMatrix::from_row_slice(2, 2, &[3.0, 0.5, 0.0, 0.4]);
    let sys = System {
        a: d.clone(),
        b: DMatrix::zeros(2, 1),
        q: DMatrix::identity(2, 2),
        r: DMatrix::identity(1, 1),
        noise_std: 1.0,
        x0: nalgebra::DVector::zeros(2),
        mult_noise: 0.0,
    };
    let mut plant = SimPlant::new(&sys);
    let dm = plant.closed_loop(&DMatrix::zeros(1, 2));
    let mut rng = ChaCha8Rng::seed_from_u64(9);
    for _ in 0..1000 {
        plant.step_closed_loop(&dm, &mut rng);
    }
    let s: &ScaledVec = plant.state();
    assert!(s.is_finite());
    assert!(
        s.log2_norm() > 1500.0,
        "state should be ~2^1585, is 2^{}",
        s.log2_norm()
    );
    assert!(s.to_plain().is_none(), "does not fit in f64");
}

#[test]
fn too_few_episodes_are_rejected_with_the_paper_condition() {
    let q = DMatrix::identity(2, 2);
    let r = DMatrix::identity(3, 3);
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let cfg = LearnerConfig {
        method: Method::Sf,
        episodes: 2,
        sigma: 1.0,
        horizon: 100,
        noise_floor: 1.0,
    };
    // p = 2, r = 3: k >= 1 + ceil(3/2) = 3.
    let err = Learner::new(cfg, &q, &r, &mut rng).unwrap_err();
    assert_eq!(
        err,
        AlgorithmError::TooFewEpisodes {
            k: 2,
            p: 2,
            r: 3,
            min_k: 3
        }
    );
    assert!(err.to_string().contains("k >= 1 + ceil(r/p) = 3"), "{err}");
    assert!(Learner::new(LearnerConfig { episodes: 3, ..cfg }, &q, &r, &mut rng).is_ok());
}

#[test]
fn sp_redraws_are_counted() {
    // An SP learner's applied gains are L(theta_i) of its recorded draws.
    let s = System::paper();
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let cfg = LearnerConfig {
        method: Method::Sp,
        episodes: 4,
        sigma: 1.0,
        horizon: 200,
        noise_floor: 1.0,
    };
    let l = Learner::new(cfg, &s.q, &s.r, &mut rng).unwrap();
    assert_eq!(l.sp_params().len(), 4);
    for (theta, gain) in l.sp_params().iter().zip(l.gains()) {
        let sol = stabilizer::math::dare::lqr_from_theta(theta, &s.q, &s.r).unwrap();
        assert!((&sol.l - gain).amax() < 1e-12);
    }
    // Redraws only happen for draws without a stabilizing solution: rare here.
    assert!(l.redraws() < 4);
}

fn study(horizons: Vec<usize>, ks: Vec<usize>) -> stabilizer::sweep::SweepResult {
    let cfg = SweepConfig {
        methods: vec![Method::Sf, Method::Sp],
        strategies: vec![stabilizer::learn::Strategy::paper()],
        ks,
        sigmas: vec![1.0],
        horizons,
        reps: 200,
        seed: 20_190_101,
        random_plants: None,
    };
    run_sweep(&System::paper(), &cfg, &|| {}).unwrap()
}

#[test]
fn sf_and_sp_stabilize_the_paper_system_and_k2_is_worse() {
    let res = study(vec![200], vec![2, 4]);
    for m in [Method::Sf, Method::Sp] {
        let k4 = res.summary(m, 4, 1.0, 200).unwrap();
        let k2 = res.summary(m, 2, 1.0, 200).unwrap();
        assert!(
            k4.frac_stabilized >= 0.97,
            "{m} k=4: {:.3} stabilized",
            k4.frac_stabilized
        );
        assert!(
            k4.error_median < 0.15,
            "{m} k=4: median error {}",
            k4.error_median
        );
        // The paper: k = 2 is clearly slower and less accurate.
        assert!(
            k2.error_median > 2.0 * k4.error_median,
            "{m}: k=2 {} vs k=4 {}",
            k2.error_median,
            k4.error_median
        );
        assert!(
            k2.frac_stabilized < k4.frac_stabilized,
            "{m}: k=2 {} vs k=4 {}",
            k2.frac_stabilized,
            k4.frac_stabilized
        );
    }
}

#[test]
fn median_error_falls_as_the_horizon_grows() {
    let hs = vec![20, 50, 100, 200];
    let res = study(hs.clone(), vec![4]);
    for m in [Method::Sf, Method::Sp] {
        let meds: Vec<f64> = hs
            .iter()
            .map(|&t| res.summary(m, 4, 1.0, t).unwrap().error_median)
            .collect();
        assert!(
            meds.windows(2).all(|w| w[1] < w[0]),
            "{m}: medians {meds:?} should fall with T"
        );
    }
}

#[test]
fn sweep_is_reproducible_for_a_seed() {
    let cfg = SweepConfig {
        methods: vec![Method::Sf, Method::Sp],
        strategies: vec![stabilizer::learn::Strategy::paper()],
        ks: vec![3],
        sigmas: vec![1.0],
        horizons: vec![60],
        reps: 20,
        seed: 1,
        random_plants: None,
    };
    let a = run_sweep(&System::paper(), &cfg, &|| {}).unwrap();
    let b = run_sweep(&System::paper(), &cfg, &|| {}).unwrap();
    assert_eq!(a.records, b.records);
    let c = run_sweep(&System::paper(), &SweepConfig { seed: 2, ..cfg }, &|| {}).unwrap();
    assert_ne!(a.records, c.records);
}

/// A case the fresh-seed exploration found: the closed loop's eigenvalues
/// (0.11 +- 0.09i, -0.27) defeat nalgebra's Schur iteration, which made
/// the solve fail with "non-finite input".
#[test]
fn dare_verifies_a_closed_loop_schur_does_not_converge_on() {
    let (a, b, q, rr) = random_system(16783416022674492057, 3, 3, 1.373344521752785);
    let sol = solve_dare(&a, &b, &q, &rr).expect("controllable, B invertible");
    assert!(
        (sol.closed_loop_rho - 0.2704428).abs() < 1e-6,
        "{}",
        sol.closed_loop_rho
    );
    assert!(sol.residual <= 1e-10);
}
