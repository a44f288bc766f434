//! Families of random unstable plants for the sweep (`sweep
//! --random-plants n=20,r=2,unstable=2`): each replication draws its own
//! plant from the family with its own seed.
//!
//! A plant of the family: `A = V diag(lambda) V'` with `V` orthogonal (the
//! Q factor of a QR of a Gaussian matrix, column signs fixed by R's
//! diagonal), `unstable` eigenvalues with `|lambda|` uniform in
//! [`UNSTABLE_MIN`, `UNSTABLE_MAX`] and a random sign, the rest uniform in
//! (-[`STABLE_MAX`], [`STABLE_MAX`]); `B` with N(0, 1) entries; `Q = I`, `R
//! = I`, noise std 1, starting at zero.

use nalgebra::{DMatrix, DVector};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};

use crate::system::System;

/// Smallest |lambda| of an unstable mode.
pub const UNSTABLE_MIN: f64 = 1.15;
/// Largest |lambda| of an unstable mode.
pub const UNSTABLE_MAX: f64 = 1.35;
/// The stable modes' eigenvalues lie in (-STABLE_MAX, STABLE_MAX).
pub const STABLE_MAX: f64 = 0.9;

/// A family of random plants: `n` states, `r` inputs, `unstable` unstable modes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct RandomFamily {
    pub n: usize,
    pub r: usize,
    pub unstable: usize,
}

impl std::fmt::Display for RandomFamily {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "n={},r={},unstable={}", self.n, self.r, self.unstable)
    }
}

impl std::str::FromStr for RandomFamily {
    type Err = String;

    /// `n=20,r=2,unstable=2` (any order; all three keys required).
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let usage = "give the family as n=STATES,r=INPUTS,unstable=MODES, e.g. n=20,r=2,unstable=2";
        let (mut n, mut r, mut k) = (None, None, None);
        for part in s.split(',').map(str::trim).filter(|p| !p.is_empty()) {
            let (key, value) = part
                .split_once('=')
                .ok_or_else(|| format!("`{part}` is not key=value; {usage}"))?;
            let v: usize = value
                .trim()
                .parse()
                .map_err(|_| format!("`{value}` in `{part}` is not a whole number; {usage}"))?;
            match key.trim() {
                "n" => n = Some(v),
                "r" => r = Some(v),
                "unstable" => k = Some(v),
                other => return Err(format!("unknown key `{other}`; {usage}")),
            }
        }
        let (Some(n), Some(r), Some(unstable)) = (n, r, k) else {
            return Err(format!("`{s}` misses a key; {usage}"));
        };
        let f = RandomFamily { n, r, unstable };
        f.validate()?;
        Ok(f)
    }
}

impl RandomFamily {
    /// At least one state and one input, at most `n` unstable modes, and a
    /// size a sweep can run (n <= 1000).
    pub fn validate(&self) -> Result<(), String> {
        if self.n == 0 || self.r == 0 {
            return Err(format!(
                "a plant needs at least one state and one input (got n = {}, r = {})",
                self.n, self.r
            ));
        }
        if self.unstable > self.n {
            return Err(format!(
                "{} unstable modes for {} states; give unstable <= n",
                self.unstable, self.n
            ));
        }
        if self.n > 1000 || self.r > 1000 {
            return Err(format!(
                "n = {}, r = {}: the sweep draws dense plants; use at most 1000 of each",
                self.n, self.r
            ));
        }
        Ok(())
    }

    /// The family's plant for `seed`.
    pub fn draw(&self, seed: u64) -> System {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let (n, r) = (self.n, self.r);
        let normal = |rng: &mut ChaCha8Rng| -> f64 { StandardNormal.sample(rng) };
        let g = DMatrix::from_fn(n, n, |_, _| normal(&mut rng));
        let qr = g.qr();
        let mut v = qr.q();
        let rr = qr.r();
        for j in 0..n {
            if rr[(j, j)] < 0.0 {
                v.column_mut(j).neg_mut();
            }
        }
        let lambda: Vec<f64> = (0..n)
            .map(|i| {
                let u = uniform(&mut rng);
                if i < self.unstable {
                    let m = UNSTABLE_MIN + (UNSTABLE_MAX - UNSTABLE_MIN) * u;
                    if uniform(&mut rng) < 0.5 { m } else { -m }
                } else {
                    STABLE_MAX * (2.0 * u - 1.0)
                }
            })
            .collect();
        let a = &v * DMatrix::from_diagonal(&DVector::from_vec(lambda)) * v.transpose();
        // Exactly symmetric, as V diag V' is in exact arithmetic.
        let a = (&a + a.transpose()) * 0.5;
        let b = DMatrix::from_fn(n, r, |_, _| normal(&mut rng));
        System {
            a,
            b,
            q: DMatrix::identity(n, n),
            r: DMatrix::identity(r, r),
            noise_std: 1.0,
            x0: DVector::zeros(n),
            mult_noise: 0.0,
        }
    }
}

/// Uniform in [0, 1) from the top 53 bits.
fn uniform<R: Rng + ?Sized>(rng: &mut R) -> f64 {
    (rng.next_u64() >> 11) as f64 / (1u64 << 53) as f64
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_family_plant_has_the_stated_spectrum_and_is_reproducible() {
        let f: RandomFamily = "n=20, r=2, unstable=3".parse().unwrap();
        assert_eq!(
            f,
            RandomFamily {
                n: 20,
                r: 2,
                unstable: 3
            }
        );
        let s = f.draw(7);
        assert_eq!(s.a, f.draw(7).a);
        assert_ne!(s.a, f.draw(8).a);
        assert_eq!((s.p(), s.r_dim()), (20, 2));
        let eig = s.a.clone().symmetric_eigen().eigenvalues;
        let unstable = eig.iter().filter(|l| l.abs() > 1.0).count();
        assert_eq!(unstable, 3, "{eig}");
        assert!(eig.iter().all(|l| l.abs() < UNSTABLE_MAX + 1e-9));
        assert!(
            eig.iter()
                .filter(|l| l.abs() < 1.0)
                .all(|l| l.abs() < STABLE_MAX + 1e-9)
        );
        assert!(
            eig.iter()
                .filter(|l| l.abs() > 1.0)
                .all(|l| l.abs() > UNSTABLE_MIN - 1e-9)
        );
    }

    #[test]
    fn bad_families_are_refused_with_the_reason() {
        for bad in [
            "n=3,r=1,unstable=4",
            "n=3,r=1",
            "n=0,r=1,unstable=0",
            "n=3,x=1,unstable=1",
            "n=a,r=1,unstable=1",
        ] {
            let e = bad.parse::<RandomFamily>().unwrap_err();
            assert!(
                e.contains("n=STATES") || e.contains("unstable <= n") || e.contains("at least one"),
                "{bad}: {e}"
            );
        }
    }
}
