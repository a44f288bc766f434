use rand::SeedableRng;
use stabilizer::algorithm::{LearnerConfig, Method};
use stabilizer::math::dare::solve_dare;
use stabilizer::sim::run_replication;
use stabilizer::system::System;
fn main() {
    let s = System::paper();
    let sol = solve_dare(&s.a, &s.b, &s.q, &s.r).unwrap();
    println!("K={:.4}L={:.4}rho={:.4} res={:e} it={}", sol.k, sol.l, sol.closed_loop_rho, sol.residual, sol.iterations);
    for method in [Method::Sf, Method::Sp] {
        for k in [2, 3, 4, 5] {
            for sigma in [0.01, 0.1, 1.0, 3.0, 10.0] {
                for t in [20, 50, 200, 1000] {
                    let mut errs = vec![];
                    let mut stab = 0;
                    let mut expl = 0;
                    let n = 200;
                    for rep in 0..n {
                        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(rep * 7919 + t as u64);
                        let cfg = LearnerConfig { method, episodes: k, sigma, horizon: t, noise_floor: 1.0 };
                        let r = run_replication(&s, cfg, &mut rng).unwrap();
                        errs.push(r.error);
                        stab += r.stabilized as usize;
                        expl += r.exploded as usize;
                    }
                    errs.sort_by(|a, b| a.total_cmp(b));
                    println!("{method} k={k} sigma={sigma} T={t}: stab={:.2} expl={:.2} med={:.3}", stab as f64 / n as f64, expl as f64/n as f64, errs[n as usize / 2]);
                }
            }
        }
    }
}
