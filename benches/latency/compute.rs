//! Compute per step, single-threaded: the controller kernel u = L x (glam,
//! the dense loop, nalgebra dynamic and static), one least-squares update,
//! one Riccati solve and the estimator's end-of-exploration computation.

use std::hint::black_box;
use std::time::Instant;

use nalgebra::{DMatrix, DVector, SMatrix, SVector};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};

use stabilizer::algorithm::{Learner, LearnerConfig, Method};
use stabilizer::math::dare::solve_dare;
use stabilizer::math::lstsq::OnlineLs;
use stabilizer::roles::controller::GainKernel;
use stabilizer::sim::SimPlant;
use stabilizer::system::System;

use super::common::{Hist, unique};

/// Times `batches` batches of `batch` calls of `f` (after a tenth as many
/// warm-up batches) and records the mean time per call of every batch.
/// Kernels of a few ns are below the clock's resolution one by one; a
/// batch of 1000 is not, and its spread still shows preemptions.
pub fn time_batches(batch: usize, batches: usize, mut f: impl FnMut()) -> Hist {
    let mut h = if batch > 1 { Hist::ps() } else { Hist::ns() };
    for b in 0..batches + batches / 10 + 1 {
        let t0 = Instant::now();
        for _ in 0..batch {
            f();
        }
        let dt = t0.elapsed().as_nanos() as f64 / batch as f64;
        if b > batches / 10 {
            h.record_ns(dt);
        }
    }
    h
}

fn gauss(rng: &mut ChaCha8Rng) -> f64 {
    StandardNormal.sample(rng)
}

/// The compute rows: (name, histogram of ns per call).
pub fn compute_rows(quick: bool) -> Result<Vec<(&'static str, Hist)>, String> {
    let scale = if quick { 10 } else { 1 };
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    let l: Vec<f64> = (0..9).map(|_| gauss(&mut rng)).collect();
    let x = [0.3, -1.2, 2.5];
    let mut out = Vec::new();

    let glam = GainKernel::glam(&l, 3, 3);
    if !matches!(glam, GainKernel::Small { .. }) {
        return Err("GainKernel::glam(p = 3) did not build the glam kernel".into());
    }
    let mut u = [0.0; 3];
    out.push((
        "kernel u=Lx glam DMat4",
        time_batches(1000, 20_000 / scale, || {
            glam.apply(black_box(&x), black_box(&mut u));
        }),
    ));
    let dense = GainKernel::Dense {
        l: l.clone(),
        p: 3,
        r: 3,
    };
    out.push((
        "kernel u=Lx dense loop",
        time_batches(1000, 20_000 / scale, || {
            dense.apply(black_box(&x), black_box(&mut u));
        }),
    ));
    let dm = DMatrix::from_row_slice(3, 3, &l);
    let dv = DVector::from_row_slice(&x);
    out.push((
        "kernel u=Lx nalgebra DMatrix",
        time_batches(1000, 5_000 / scale, || {
            black_box(black_box(&dm) * black_box(&dv));
        }),
    ));
    let sm = SMatrix::<f64, 3, 3>::from_row_slice(&l);
    let sv = SVector::<f64, 3>::from_row_slice(&x);
    out.push((
        "kernel u=Lx nalgebra SMatrix",
        time_batches(1000, 20_000 / scale, || {
            black_box(black_box(&sm) * black_box(&sv));
        }),
    ));

    // One Givens QR update of the online least squares (p = 3 regressors,
    // 3 outputs), on a fresh factor every 1000 rows.
    let rows: Vec<[f64; 6]> = (0..1000)
        .map(|_| std::array::from_fn(|_| gauss(&mut rng)))
        .collect();
    let mut ls = OnlineLs::new(3, 3);
    let mut i = 0;
    out.push((
        "lstsq OnlineLs::add_row",
        time_batches(1000, 2_000 / scale, || {
            if i == rows.len() {
                i = 0;
                ls = OnlineLs::new(3, 3);
            }
            let r = &rows[i];
            let _ = black_box(ls.add_row(black_box(&r[..3]), black_box(&r[3..]), 0));
            i += 1;
        }),
    ));

    let sys = System::paper();
    solve_dare(&sys.a, &sys.b, &sys.q, &sys.r).map_err(|e| format!("dare: {e}"))?;
    out.push((
        "dare solve (paper p=3)",
        time_batches(1, 5_000 / scale, || {
            let _ = black_box(solve_dare(black_box(&sys.a), &sys.b, &sys.q, &sys.r));
        }),
    ));

    let learner = explored_learner(&sys)?;
    out.push((
        "Learner::finish k=4 T=200",
        time_batches(1, 2_000 / scale, || {
            let _ = black_box(black_box(&learner).finish());
        }),
    ));
    Ok(out)
}

/// What one idle iteration of the controller's wait loop costs (in spin
/// mode it runs these back to back until a state arrives, so they set the
/// granularity at which a new state is noticed): an empty `receive()`,
/// `Transport::stop_requested()` and `Transport::state_publishers()`, on a
/// transport of a private loop with nobody else attached.
pub fn poll_rows(quick: bool) -> Result<Vec<(&'static str, Hist)>, String> {
    use stabilizer::transport::{Role, Transport};
    let scale = if quick { 10 } else { 1 };
    let t = Transport::open(&unique("poll"), Role::Controller).map_err(|e| e.to_string())?;
    let state = t.state_subscriber(16).map_err(|e| e.to_string())?;
    let gain = t.gain_subscriber().map_err(|e| e.to_string())?;
    Ok(vec![
        (
            "poll: Subscriber::receive (empty)",
            time_batches(1000, 2_000 / scale, || {
                let _ = black_box(state.receive().map(|s| s.is_some()));
            }),
        ),
        (
            "poll: Transport::stop_requested",
            time_batches(1000, 2_000 / scale, || {
                black_box(t.stop_requested());
            }),
        ),
        (
            "poll: Transport::state_publishers",
            time_batches(1000, 2_000 / scale, || {
                black_box(t.state_publishers());
            }),
        ),
        (
            "poll: gain receive (empty)",
            time_batches(1000, 2_000 / scale, || {
                let _ = black_box(gain.receive().map(|s| s.is_some()));
            }),
        ),
    ])
}

/// An SF learner (k = 4, T = 200, sigma = 1) fed a simulated exploration,
/// driven as `stabilizer::sim::run_replication` does; the first seed whose
/// data gives a gain.
fn explored_learner(sys: &System) -> Result<Learner, String> {
    for seed in 0..50u64 {
        let mut rng = ChaCha8Rng::seed_from_u64(1000 + seed);
        let cfg = LearnerConfig {
            method: Method::Sf,
            episodes: 4,
            sigma: 1.0,
            horizon: 200,
            noise_floor: sys.noise_std,
        };
        let mut learner = Learner::new(cfg, &sys.q, &sys.r, &mut rng).map_err(|e| e.to_string())?;
        let mut plant = SimPlant::new(sys);
        let mut d = Vec::new();
        let mut prev = plant.state().clone();
        for t in 0..learner.total_steps() as u64 {
            let Some(e) = learner.episode_of(t) else {
                break;
            };
            if t == learner.episode_start(e) {
                d = plant.closed_loop(&learner.gains()[e]);
            }
            plant.step_closed_loop(&d, &mut rng);
            let next = plant.state();
            learner.observe(t, &prev, next);
            prev.clone_from(next);
        }
        if learner.finish().is_ok() {
            return Ok(learner);
        }
    }
    Err("no seed of 50 gave a learned gain".into())
}
