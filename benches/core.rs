//! Benchmarks of the numerical core: the Riccati solve, one SF replication,
//! the throughput of the default Monte Carlo sweep, and the estimator's fit
//! (row update and solve) at p = 3, 64, 256.
//!
//! Run with `cargo bench --bench core`. Results and targets: BENCHMARKS.md.

use std::hint::black_box;
use std::time::Duration;

use criterion::{
    BenchmarkId, Criterion, SamplingMode, Throughput, criterion_group, criterion_main,
};
use nalgebra::DMatrix;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};

use stabilizer::algorithm::{LearnerConfig, Method};
use stabilizer::math::dare::solve_dare;
use stabilizer::math::spectral_radius;
use stabilizer::sim::run_replication;
use stabilizer::sweep::{SweepConfig, run_sweep};
use stabilizer::system::System;

/// A random `(A, B, Q, R)` with p = r = n: Gaussian A rescaled to spectral
/// radius `rho`, Gaussian B (square, so almost surely invertible and the
/// pair controllable), Q = I, R = I. Fixed seed, so every run benches the
/// same system.
fn random_system(
    n: usize,
    rho: f64,
    seed: u64,
) -> (DMatrix<f64>, DMatrix<f64>, DMatrix<f64>, DMatrix<f64>) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut gauss = |r: usize, c: usize| {
        DMatrix::from_fn(r, c, |_, _| {
            let z: f64 = StandardNormal.sample(&mut rng);
            z
        })
    };
    let a0 = gauss(n, n);
    let a = &a0 * (rho / spectral_radius(&a0).expect("finite random matrix"));
    let b = gauss(n, n) / (n as f64).sqrt();
    (a, b, DMatrix::identity(n, n), DMatrix::identity(n, n))
}

fn bench_dare(c: &mut Criterion) {
    let mut group = c.benchmark_group("dare");
    group.warm_up_time(Duration::from_secs(1));
    group.measurement_time(Duration::from_secs(3));

    let paper = System::paper();
    let sol = solve_dare(&paper.a, &paper.b, &paper.q, &paper.r)
        .expect("paper system has a DARE solution");
    eprintln!(
        "dare p=r=3 (paper): {} doubling steps, residual {:.1e}, closed-loop rho {:.4}",
        sol.iterations, sol.residual, sol.closed_loop_rho
    );
    group.bench_function(BenchmarkId::new("solve", "p3_paper"), |bench| {
        bench.iter(|| {
            solve_dare(
                black_box(&paper.a),
                black_box(&paper.b),
                black_box(&paper.q),
                black_box(&paper.r),
            )
            .unwrap()
        })
    });

    for n in [10, 20] {
        let (a, b, q, r) = random_system(n, 1.2, 0x5eed_0000 + n as u64);
        let sol = solve_dare(&a, &b, &q, &r).expect("random system is stabilizable");
        eprintln!(
            "dare p=r={n} (random, rho(A) = 1.2): {} doubling steps, residual {:.1e}, closed-loop rho {:.4}",
            sol.iterations, sol.residual, sol.closed_loop_rho
        );
        group.bench_function(BenchmarkId::new("solve", format!("p{n}_random")), |bench| {
            bench.iter(|| {
                solve_dare(black_box(&a), black_box(&b), black_box(&q), black_box(&r)).unwrap()
            })
        });
    }
    group.finish();
}

fn bench_replication(c: &mut Criterion) {
    let mut group = c.benchmark_group("replication");
    group.warm_up_time(Duration::from_secs(1));
    group.measurement_time(Duration::from_secs(3));
    let system = System::paper();
    let cfg = LearnerConfig {
        method: Method::Sf,
        episodes: 4,
        sigma: 1.0,
        horizon: 200,
        noise_floor: system.noise_std,
    };
    group.bench_function("sf_T200_k4_sigma1", |bench| {
        let mut rng = ChaCha8Rng::seed_from_u64(2019);
        bench.iter(|| run_replication(black_box(&system), black_box(cfg), &mut rng).unwrap())
    });
    group.finish();
}

fn bench_sweep(c: &mut Criterion) {
    let system = System::paper();
    let config = SweepConfig::default();
    let total = config.total() as u64;
    let mut group = c.benchmark_group("sweep");
    group.sample_size(10);
    group.sampling_mode(SamplingMode::Flat);
    group.warm_up_time(Duration::from_secs(1));
    group.measurement_time(Duration::from_secs(12));
    group.throughput(Throughput::Elements(total));
    group.bench_function(
        BenchmarkId::new("default", format!("{total}_replications")),
        |bench| bench.iter(|| run_sweep(black_box(&system), black_box(&config), &|| {}).unwrap()),
    );
    group.finish();
}

/// The estimator's fit at the plant's size: one Givens-QR row update of
/// the pooled least squares (`x(t+1)` on `[x(t); u(t)]`, p + r unknowns per
/// output, p outputs) and one solve, at p = 3, 64 and 256 (r = 4). The
/// estimator runs them off the control path, once per state.
fn bench_fit(c: &mut Criterion) {
    use stabilizer::math::lstsq::OnlineLs;
    let mut group = c.benchmark_group("fit");
    group.warm_up_time(Duration::from_secs(1));
    group.measurement_time(Duration::from_secs(3));
    for p in [3usize, 64, 256] {
        let r = 4;
        let mut rng = ChaCha8Rng::seed_from_u64(p as u64);
        let mut row = |n: usize| -> Vec<f64> {
            (0..n)
                .map(|_| {
                    let z: f64 = StandardNormal.sample(&mut rng);
                    z
                })
                .collect()
        };
        let mut ls = OnlineLs::new(p + r, p);
        for _ in 0..2 * (p + r) {
            let (x, y) = (row(p + r), row(p));
            ls.add_row(&x, &y, 0).expect("finite row");
        }
        let (x, y) = (row(p + r), row(p));
        group.bench_function(BenchmarkId::new("add_row", format!("p{p}_r{r}")), |bench| {
            bench.iter_batched_ref(
                || ls.clone(),
                |l| l.add_row(black_box(&x), black_box(&y), 0),
                criterion::BatchSize::LargeInput,
            )
        });
        group.bench_function(BenchmarkId::new("solve", format!("p{p}_r{r}")), |bench| {
            bench.iter(|| ls.solve().expect("full rank"))
        });
    }
    group.finish();
}

criterion_group!(
    benches,
    bench_dare,
    bench_replication,
    bench_sweep,
    bench_fit
);
criterion_main!(benches);
