use rand::SeedableRng;
use stabilizer::algorithm::{Learner, LearnerConfig, Method};
use stabilizer::sim::run_replication;
use stabilizer::system::System;
fn main() {
    let s = System::paper();
    let args: Vec<String> = std::env::args().collect();
    let method: Method = args[1].parse().unwrap();
    let k: usize = args[2].parse().unwrap();
    let sigma: f64 = args[3].parse().unwrap();
    let t: usize = args[4].parse().unwrap();
    for rep in 0..200u64 {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(rep * 7919 + t as u64);
        let cfg = LearnerConfig { method, episodes: k, sigma, horizon: t, noise_floor: 1.0 };
        let r = run_replication(&s, cfg, &mut rng).unwrap();
        if r.stabilized { continue; } println!("{r:?}");
        {
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(rep * 7919 + t as u64);
            let mut l = Learner::new(cfg, &s.q, &s.r, &mut rng).unwrap();
            let mut plant = stabilizer::sim::SimPlant::new(&s);
            let mut prev = plant.state().clone();
            let mut d = vec![];
            for tt in 0..l.total_steps() as u64 { let e = l.episode_of(tt).unwrap(); if tt == l.episode_start(e) { d = plant.closed_loop(&l.gains()[e]); } plant.step_closed_loop(&d, &mut rng); let n = plant.state().clone(); l.observe(tt, &prev, &n); prev = n; }
            println!("  {:?}", l.estimate_theta().err());
        }
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(rep * 7919 + t as u64);
        let l = Learner::new(cfg, &s.q, &s.r, &mut rng).unwrap();
        for g in l.gains() { let d = &s.a + &s.b * g; print!(" rho_i={:.3}", stabilizer::math::spectral_radius(&d).unwrap()); }
        println!();
    }
}
#[allow(dead_code)]
fn dbg_one() {}
