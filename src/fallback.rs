//! Miss policy `gain`: a missed step is never open loop.
//!
//! The plant keeps the gain schedule the estimator publishes (the same
//! `GainMsg`s the controller takes, on the loop's gain service) and, when
//! `u(t)` misses its deadline, applies the input the controller would have
//! sent itself: `u = L x(t) + dither` with the gain in force for step `t`
//! (the newest gain whose `apply_from <= t`), clipped to the plant's own
//! input limits. The next state carries that gain's id and
//! [`crate::protocol::STATE_FLAG_FALLBACK_INPUT`] (with the missed flag:
//! the step is still a miss), so the estimator knows the input and can fit
//! the pair. Before the first gain is in force the fallback is `u = 0`.
//!
//! A pure core: no I/O, unit-tested here; [`crate::plant_api`] feeds it
//! the gain samples and asks it on a miss.

use std::collections::HashSet;

use crate::learn::Limits;
use crate::protocol::GainMsg;

/// One scheduled gain.
#[derive(Debug, Clone, PartialEq)]
struct Scheduled {
    id: u64,
    apply_from: u64,
    /// r x p, row-major.
    l: Vec<f64>,
    /// Per input (empty: none).
    dither_std: Vec<f64>,
}

/// The gain schedule of one plant session, and the fallback input.
#[derive(Debug, Clone)]
pub struct FallbackGains {
    p: usize,
    r: usize,
    session: u64,
    /// Not yet in force, by `(apply_from, id)`.
    pending: Vec<Scheduled>,
    current: Option<Scheduled>,
    seen: HashSet<u64>,
    /// Gains refused (wrong size, non-finite): counted, never applied.
    pub refused: u64,
}

impl FallbackGains {
    /// For a plant of `p` states and `r` inputs in session `session`.
    pub fn new(p: usize, r: usize, session: u64) -> Self {
        FallbackGains {
            p,
            r,
            session,
            pending: Vec::new(),
            current: None,
            seen: HashSet::new(),
            refused: 0,
        }
    }

    /// Takes a gain message. `Ok(true)`: scheduled; `Ok(false)`: already
    /// known (history replay) or for another plant session; `Err`: refused
    /// (why, in words), counted.
    pub fn on_gain(&mut self, g: &GainMsg) -> Result<bool, String> {
        if g.session != self.session || self.seen.contains(&g.gain_id) {
            return Ok(false);
        }
        let l = match g.validate(Some((self.p, self.r))) {
            Ok(l) => l.to_vec(),
            Err(e) => {
                self.refused += 1;
                return Err(format!("refused gain {} for the fallback: {e}", g.gain_id));
            }
        };
        self.seen.insert(g.gain_id);
        let dither_std = g.active_dither();
        self.pending.push(Scheduled {
            id: g.gain_id,
            apply_from: g.header.step,
            l,
            dither_std,
        });
        self.pending.sort_by_key(|s| (s.apply_from, s.id));
        Ok(true)
    }

    /// The id of the gain in force at `step` (taking every pending gain
    /// due by then), `None` before the first.
    pub fn in_force(&mut self, step: u64) -> Option<u64> {
        while self.pending.first().is_some_and(|g| g.apply_from <= step) {
            self.current = Some(self.pending.remove(0));
        }
        self.current.as_ref().map(|g| g.id)
    }

    /// The fallback input of step `step` at state `x` into `u`: `L x +
    /// dither` with the gain in force, clipped to `limits`; zero before
    /// the first gain. Returns the gain's id (`None`: zero applied).
    pub fn input(&mut self, step: u64, x: &[f64], limits: &Limits, u: &mut [f64]) -> Option<u64> {
        let id = self.in_force(step);
        let (p, r) = (self.p, self.r);
        match &self.current {
            Some(g) if id.is_some() => {
                for (i, ui) in u.iter_mut().enumerate().take(r) {
                    *ui = g.l[i * p..(i + 1) * p]
                        .iter()
                        .zip(x)
                        .map(|(a, b)| a * b)
                        .sum();
                }
                for (ui, d) in u
                    .iter_mut()
                    .zip(crate::protocol::dither(&g.dither_std, g.id, step))
                {
                    *ui += d;
                }
                limits.clip_input(&mut u[..r]);
                id
            }
            _ => {
                u.iter_mut().for_each(|v| *v = 0.0);
                None
            }
        }
    }

    /// Gains scheduled and not yet in force.
    pub fn pending(&self) -> usize {
        self.pending.len()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::protocol::{GAIN_KIND_EXPLORATION, Header};

    fn gain(id: u64, apply_from: u64, session: u64, l: &[f64], dither: &[f64]) -> GainMsg {
        let mut g = GainMsg::new(
            Header::new(2, 1, apply_from, 0, 0),
            id,
            GAIN_KIND_EXPLORATION,
            0,
            0,
            session,
            l,
        );
        if !dither.is_empty() {
            g.dither_std = dither.to_vec();
        }
        g
    }

    #[test]
    fn the_gain_in_force_is_the_newest_due_one_and_replays_are_ignored() {
        let mut f = FallbackGains::new(2, 1, 9);
        let lim = Limits::default();
        let mut u = [5.0];
        // Before any gain: zero.
        assert_eq!(f.input(0, &[1.0, 2.0], &lim, &mut u), None);
        assert_eq!(u, [0.0]);
        assert_eq!(f.on_gain(&gain(11, 3, 9, &[1.0, -1.0], &[])), Ok(true));
        assert_eq!(f.on_gain(&gain(12, 6, 9, &[2.0, 0.5], &[])), Ok(true));
        // A replay and another session's gain change nothing.
        assert_eq!(f.on_gain(&gain(11, 3, 9, &[7.0, 7.0], &[])), Ok(false));
        assert_eq!(f.on_gain(&gain(13, 4, 8, &[7.0, 7.0], &[])), Ok(false));
        assert_eq!(f.input(2, &[1.0, 2.0], &lim, &mut u), None);
        assert_eq!(f.input(3, &[1.0, 2.0], &lim, &mut u), Some(11));
        assert_eq!(u, [-1.0]);
        assert_eq!(f.input(5, &[1.0, 2.0], &lim, &mut u), Some(11));
        assert_eq!(f.input(9, &[1.0, 2.0], &lim, &mut u), Some(12));
        assert_eq!(u, [3.0]);
        assert_eq!(f.pending(), 0);
    }

    #[test]
    fn the_fallback_adds_the_controllers_dither_and_keeps_the_input_limits() {
        let mut f = FallbackGains::new(2, 1, 1);
        f.on_gain(&gain(5, 0, 1, &[0.5, 0.0], &[0.2])).unwrap();
        let mut u = [0.0];
        for step in 0..6 {
            f.input(step, &[1.0, 0.0], &Limits::default(), &mut u);
            let want = 0.5 + 0.2 * crate::protocol::dither_normal(5, step, 0);
            assert!(
                (u[0] - want).abs() < 1e-15,
                "step {step}: {} vs {want}",
                u[0]
            );
        }
        let lim = Limits {
            state: vec![],
            input: vec![0.1],
        };
        f.input(0, &[100.0, 0.0], &lim, &mut u);
        assert_eq!(u, [0.1]);
    }

    #[test]
    fn a_gain_of_the_wrong_size_is_refused_and_counted() {
        let mut f = FallbackGains::new(2, 1, 1);
        let mut g = gain(5, 0, 1, &[0.5, 0.0], &[]);
        g.l.push(1.0);
        assert!(f.on_gain(&g).is_err());
        assert_eq!(f.refused, 1);
        let mut u = [1.0];
        assert_eq!(f.input(0, &[1.0, 0.0], &Limits::default(), &mut u), None);
    }
}
