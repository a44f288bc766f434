//! Subspace exploration (`--exploration subspace`): learn and stabilize
//! only the unstable part of the plant, after Hu, Wierman & Qu (NeurIPS
//! 2022, "On the sample complexity of stabilizing LTI systems on a single
//! trajectory"). The sample cost scales with the number `k` of unstable
//! modes (`k + r` unknowns per row), not with the state dimension `p`.
//!
//! 1. **Free response**: gain zero plus the dither (the first, and only,
//!    exploration gain). The unstable modes grow geometrically out of the
//!    noise, the stable ones stay at the noise level. It ends once `||x||`
//!    passes the detection level ([`BoundedLearner::detect_level`]), the
//!    peak bound, or a row cap.
//! 2. **Subspace**: the left singular vectors of a window of the latest
//!    states whose singular values stand out of the window's noise bulk
//!    (`> SUBSPACE_GAP` times its median) span the estimate `Q` (p x
//!    k_hat, orthonormal). Plants of at most [`FULL_BASIS_MAX`] states
//!    take `Q = I` (the reduced model is the full one).
//! 3. **Reduced fit**: `y = Q' x`, `y(t+1) ~ M y(t) + N u(t)` by the
//!    Givens-QR least squares over every kept row (the inputs as applied,
//!    dither included), `k_hat + r` unknowns per row.
//! 4. **Hold**: the LQR gain `K` of `(M, N)` with cost `Q' Q_cost Q`, `R`,
//!    applied as `L = K Q'` with the dither on top (a recovery gain). When
//!    the state doubles past its lowest value under it, or passes the peak
//!    bound, a direction was missed (or the fit is poor): the window of
//!    the states' components outside `Q` is searched for directions that
//!    stand out, they are added to `Q` (at least one when the state grew:
//!    erring on the larger side is cheap), and the reduced model is refitted
//!    with all rows. A gain that hovers above the recovery level is refitted
//!    likewise every `2 (k_hat + r)` rows.
//! 5. **Commit** (`confidence`): under the held gain for at least `k_hat +
//!    r` rows, the state back at the recovery level, no direction outside
//!    `Q` standing out of the noise, and the `quantile` of `rho(M_s + N_s
//!    K)` over draws from the reduced fit's error distribution below the
//!    margin. Otherwise at the budget T (extended once to 2 T if not
//!    confident, as the bounded learner does).
//!
//! The committed [`Commitment`] is the lifted reduced model: `theta_hat =
//! [Q M Q', Q N]` (the dynamics outside `Q` are not estimated: zero there),
//! `lqr.l = K Q'`, `lqr.k = Q P Q'` (P the reduced Riccati solution), and
//! `estimated_rho = rho(M + N K)`, the reduced closed loop's. Its distance
//! to the true theta is therefore not an estimation error in the usual
//! sense: the stable part is left out on purpose.
//!
//! A reduced model whose unstable mode does not respond to any input (its
//! left eigenvector `w` has `w' N` within [`UNSTABILIZABLE_T`] standard
//! errors of zero on `16 (k_hat + r)` rows while the state grows, or past
//! ten times the peak bound) fails with
//! [`AlgorithmError::NotStabilizable`]: no gain of these inputs can hold it.

use nalgebra::{Complex, DMatrix, DVector};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};
use serde::{Deserialize, Serialize};

use super::*;
use crate::algorithm::AlgorithmError;

/// Rows per unknown of the reduced model (`k_hat + r`) before its input
/// response may be judged too weak to hold the plant.
const UNSTABILIZABLE_ROWS: usize = 16;
use crate::math::dare::{DareSolution, lqr_from_theta};
use crate::math::lstsq::OnlineLs;
use crate::math::scaled::scale_pow2;
use crate::math::spectral_radius;
use crate::math::splitmix64 as splitmix;

/// Plants of at most this many states take the full basis `Q = I`: the
/// reduced model costs as many rows as the full one, and the growth of a
/// few states says little about which of them are unstable.
pub const FULL_BASIS_MAX: usize = 6;
/// A direction stands out of the window's noise when its singular value
/// is this many times the window's median one.
pub const SUBSPACE_GAP: f64 = 3.0;
/// States in the window the subspace is read from.
pub const SUBSPACE_WINDOW: usize = 8;
/// A mode whose input response `|w' N|` is below this many standard errors
/// counts as not moved by the inputs.
pub const UNSTABILIZABLE_T: f64 = 2.0;
/// The free response ends once `||x||` passes this many times `sqrt(p)`
/// noise levels (at most a quarter of the peak bound).
pub const DETECT_FACTOR: f64 = 10.0;
/// A gain is held for at least this fraction of the free response's rows
/// before it may be committed ([`BoundedLearner::min_hold`]).
pub const HOLD_FRACTION: f64 = 0.5;
/// ... and at least this fraction of the peak bound.
pub const DETECT_FRACTION: f64 = 0.1;

/// One kept row, at its power-of-two scale `2^exp`: `x` (p), `next` =
/// `x(t+1)` (p, same scale), `u` = the applied input (r, same scale).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub(super) struct StoredRow {
    x: Vec<f64>,
    next: Vec<f64>,
    u: Vec<f64>,
    exp: i32,
}

/// The subspace learner's own state (empty for the other explorations).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub(super) struct SubspaceState {
    /// `Q`, p x k_hat with orthonormal columns (0 columns: not yet).
    basis: DMatrix<f64>,
    /// Every kept row, for refits on a grown basis.
    rows: Vec<StoredRow>,
    /// The reduced fit `y(t+1) ~ [M N] [y; u]` on the current basis.
    reduced: Option<OnlineLs>,
    /// Rows kept since the basis last grew.
    #[serde(default)]
    since_grow: usize,
    /// Rows the free response took.
    #[serde(default)]
    free_rows: usize,
}

impl Default for SubspaceState {
    fn default() -> Self {
        SubspaceState {
            basis: DMatrix::zeros(0, 0),
            rows: Vec::new(),
            reduced: None,
            since_grow: 0,
            free_rows: 0,
        }
    }
}

impl SubspaceState {
    /// Checks a state read back from a checkpoint against the plant.
    pub(super) fn check(&self, p: usize, r: usize) -> Result<(), String> {
        let k = self.basis.ncols();
        if k > 0 && self.basis.nrows() != p {
            return Err(format!(
                "subspace basis is {:?}, expected {p} rows",
                self.basis.shape()
            ));
        }
        if !self.basis.iter().all(|v| v.is_finite()) {
            return Err("subspace basis holds a non-finite number".into());
        }
        for (i, row) in self.rows.iter().enumerate() {
            if row.x.len() != p || row.next.len() != p || row.u.len() != r {
                return Err(format!("subspace row {i} has the wrong length"));
            }
            if row.exp.unsigned_abs() > 1 << 24 {
                return Err(format!("subspace row {i}: scale exponent out of range"));
            }
        }
        if let Some(ls) = &self.reduced {
            ls.check_shape(k + r, k)?;
            if !ls.is_finite() {
                return Err("the reduced fit holds a non-finite number".into());
            }
        }
        Ok(())
    }
}

/// `2^e` times the columns' values, all at the largest exponent.
fn window(cols: &[(&[f64], i32)], p: usize) -> DMatrix<f64> {
    let emax = cols.iter().map(|(_, e)| *e).max().unwrap_or(0);
    DMatrix::from_fn(p, cols.len(), |i, j| {
        scale_pow2(cols[j].0[i], cols[j].1 - emax)
    })
}

/// Left singular vectors and singular values of `m`, largest first.
fn left_singular(m: &DMatrix<f64>) -> Option<(DMatrix<f64>, Vec<f64>)> {
    if m.is_empty() || !m.iter().all(|v| v.is_finite()) {
        return None;
    }
    let svd = nalgebra::SVD::try_new(m.clone(), true, false, f64::EPSILON, 1000)?;
    let u = svd.u?;
    let mut idx: Vec<usize> = (0..svd.singular_values.len()).collect();
    idx.sort_by(|a, b| svd.singular_values[*b].total_cmp(&svd.singular_values[*a]));
    let s = idx.iter().map(|i| svd.singular_values[*i]).collect();
    let u = DMatrix::from_fn(u.nrows(), idx.len(), |r, c| u[(r, idx[c])]);
    Some((u, s))
}

impl BoundedLearner {
    pub(super) fn is_subspace(&self) -> bool {
        self.strategy.exploration == Exploration::Subspace
    }

    /// The estimated unstable subspace's dimension k_hat (0 before the
    /// first estimate).
    pub fn subspace_dim(&self) -> usize {
        self.sub.basis.ncols()
    }

    /// The estimated unstable subspace's basis `Q` (p x k_hat, orthonormal
    /// columns; 0 columns before the first estimate).
    pub fn subspace_basis(&self) -> &DMatrix<f64> {
        &self.sub.basis
    }

    /// The subspace learner's dither per input: the input limits' (a
    /// tenth of each limit) when the plant has them, otherwise `sigma`
    /// noise levels per input, the input a gain of the paper's scale sigma
    /// puts out for a state one noise level along one coordinate. Under
    /// zero gain it is the only input, and it is what identifies `N`.
    pub(super) fn subspace_dither(&self) -> Vec<f64> {
        let d = self.limit_dither();
        if !d.is_empty() {
            return d;
        }
        vec![self.cfg.sigma * self.cfg.noise_floor; self.r]
    }

    /// `||x||` at which the free response ends: `DETECT_FACTOR sqrt(p)`
    /// noise levels (the stable part's norm is about `sqrt(p)` of them),
    /// at most a quarter of the peak bound.
    pub fn detect_level(&self) -> f64 {
        let p = self.p as f64;
        (DETECT_FACTOR * p.sqrt())
            .max(self.strategy.peak_bound * DETECT_FRACTION)
            .min(self.strategy.peak_bound / 2.0)
            * self.cfg.noise_floor
    }

    /// log2 of the peak bound `P noise_floor` (the full one: the free
    /// response is the only exploration episode).
    fn peak_log2(&self) -> f64 {
        (self.strategy.peak_bound * self.cfg.noise_floor).log2()
    }

    /// The first gain: zero input plus the dither.
    pub(super) fn start_free_response(&mut self) -> Decision {
        self.phase = Phase::Exploring { episode: 0 };
        let dither = self.subspace_dither();
        self.issue_with_dither(
            GainKind::Exploration,
            DMatrix::zeros(self.r, self.p),
            Some(0),
            dither,
        )
    }

    fn issue_with_dither(
        &mut self,
        kind: GainKind,
        gain: DMatrix<f64>,
        episode: Option<usize>,
        dither: Vec<f64>,
    ) -> Decision {
        let d = self.issue(kind, gain, episode);
        let id = self.current;
        self.gains[id].dither_std = dither;
        d
    }

    /// Keeps a fitted row for later refits and adds it to the reduced fit.
    pub(super) fn subspace_keep_row(&mut self, x: &[f64], next: &[f64], u: &[f64], exp: i32) {
        if let Some(ls) = self.sub.reduced.as_mut() {
            let q = &self.sub.basis;
            let (z, y) = reduced_row(q, x, next, u);
            // A non-finite row is refused and simply not added.
            let _ = ls.add_row(&z, &y, exp);
        }
        self.sub.since_grow += 1;
        self.sub.rows.push(StoredRow {
            x: x.to_vec(),
            next: next.to_vec(),
            u: u.to_vec(),
            exp,
        });
    }

    /// The reduced fit's residual variance per coordinate of `y`.
    pub(super) fn subspace_noise_variance(&self) -> Option<f64> {
        self.sub.reduced.as_ref()?.residual_variance()
    }

    /// Rows of the reduced fit.
    fn reduced_rows(&self) -> usize {
        self.sub.reduced.as_ref().map_or(0, |l| l.rows())
    }

    fn unknowns(&self) -> usize {
        self.subspace_dim() + self.r
    }

    /// A row under the current gain, subspace exploration (`lx` = log2
    /// ||x(t+1)||).
    pub(super) fn subspace_row(&mut self, t: u64, lx: f64, near_limit: bool) -> Decision {
        if self.subspace_dim() == 0 {
            let cap = self.episode_cap().max(2 * (FULL_BASIS_MAX + self.r));
            let cap = if self.p <= FULL_BASIS_MAX {
                2 * (self.p + self.r)
            } else {
                cap
            };
            let end = lx > self.detect_level().log2()
                || lx > self.peak_log2()
                || near_limit
                || self.seg_rows >= cap
                || t + 1 >= self.deadline;
            if !end {
                return Decision::Keep;
            }
            if near_limit {
                self.counts.limit_stops += 1;
            }
            self.counts.episodes += 1;
            self.sub.free_rows = self.seg_rows;
            return self.grow_and_hold(true, f64::NEG_INFINITY);
        }
        if t + 1 >= self.deadline {
            return self.subspace_commit(t);
        }
        // A new gain shows its effect from its second row on (its first
        // row's state was already under way).
        let grew = self.seg_rows >= 2
            && (lx > self.rec_min_log2 + 1.0
                || lx > self.peak_log2()
                || (near_limit && lx > self.rec_min_log2));
        if grew {
            // The state grows under the gain: refit with the rows so far,
            // on a basis grown by any direction that now stands out. Only
            // growth past twice the recovery level is evidence against the
            // inputs (a state at the noise level doubles by chance).
            self.counts.refits += 1;
            let evidence = lx > self.recovery_level().log2() + 1.0;
            return self.grow_and_hold(
                false,
                if evidence {
                    lx - self.peak_log2()
                } else {
                    f64::NEG_INFINITY
                },
            );
        }
        self.rec_min_log2 = self.rec_min_log2.min(lx);
        let k_r = self.unknowns();
        // No growth: at the recovery level, or near the lowest state under
        // this gain (a transient that decays).
        let settled = lx <= self.recovery_level().log2() || lx <= self.rec_min_log2 + 0.5;
        if self.strategy.commit == Commit::Confidence
            && self.seg_rows >= self.min_hold()
            && settled
            && let Some(d) = self.try_subspace_commit(t)
        {
            return d;
        }
        if self.seg_rows % (2 * k_r).max(8) == 0 {
            // Hovering (or not yet confident): refit with the rows so far,
            // on a basis grown by any direction that now stands out.
            self.counts.refits += 1;
            return self.grow_and_hold(false, f64::NEG_INFINITY);
        }
        Decision::Keep
    }

    /// Rows under a gain before it may be committed: at least `k_hat + r`
    /// (and 4), and a share of the free response's length: an unstable
    /// mode the free response left at the noise level grows out of it
    /// under the held gain in about as many rows as the detected ones took.
    fn min_hold(&self) -> usize {
        self.unknowns()
            .max(4)
            .max((HOLD_FRACTION * self.sub.free_rows as f64).ceil() as usize)
    }

    /// Grows the basis by the directions that stand out of the latest
    /// states' components outside it (at least one at the `first`
    /// estimate), refits the reduced model and holds the plant with its
    /// LQR gain. `grew`: log2 of the state over the peak bound when it
    /// grew under the last gain (`-inf`: it did not); then a mode the fit
    /// cannot move ends the run.
    fn grow_and_hold(&mut self, first: bool, grew: f64) -> Decision {
        let before = self.subspace_dim();
        self.grow_basis(first);
        if self.subspace_dim() != before || self.sub.reduced.is_none() {
            self.sub.since_grow = 0;
            self.rebuild_reduced();
        }
        // Evidence on the current basis: `per` rows per unknown, since it
        // last grew (a new direction's input response rests on the rows
        // that excited it); past ten times the peak bound, the rows so far
        // must do.
        let escaped = grew > 10f64.log2();
        let rows = |per: usize| {
            let need = per * self.unknowns();
            self.reduced_rows() >= need && (self.sub.since_grow >= need || escaped)
        };
        let enough = rows(4);
        let grew = grew > f64::NEG_INFINITY;
        match self.reduced_fit(self.prior_weight()) {
            Ok((theta, sol)) => {
                // A mode the fit cannot move, seen on
                // `UNSTABILIZABLE_ROWS` rows per unknown while the state
                // grows: no gain of these inputs holds it. The test is
                // repeated at every refit, so it needs far more rows than a
                // fit does: at 4 and at 8 per unknown a weak input (|b| ~
                // 0.6 of the noise) read as none in 1 of 30 small plants.
                if grew
                    && rows(UNSTABILIZABLE_ROWS)
                    && let Some(e) = self.unstabilizable(&theta, false)
                {
                    return self.fail(e.to_string());
                }
                let l = &sol.l * self.sub.basis.transpose();
                self.counts.recoveries += 1;
                self.adapt_noise_floor();
                self.phase = Phase::Recovering;
                self.rec_min_log2 = f64::INFINITY;
                let dither = self.subspace_dither();
                self.issue_with_dither(GainKind::Recovery, l, None, dither)
            }
            Err(e) => {
                if enough {
                    // No stabilizing gain for the fitted reduced model:
                    // name its unstable modes and how weakly the inputs
                    // reach them.
                    let why = self
                        .sub
                        .reduced
                        .as_ref()
                        .and_then(|ls| ls.solve().ok())
                        .and_then(|theta| self.unstabilizable(&theta, true))
                        .unwrap_or(e);
                    return self.fail(why.to_string());
                }
                // Too few rows to tell: go on under the current gain.
                self.seg_rows = 0;
                self.rec_min_log2 = f64::INFINITY;
                Decision::Keep
            }
        }
    }

    /// Adds to the basis the window's directions (outside the basis) whose
    /// singular values stand out of its noise bulk.
    fn grow_basis(&mut self, force: bool) {
        let (p, k) = (self.p, self.subspace_dim());
        if k >= p {
            return;
        }
        if p <= FULL_BASIS_MAX || p - k <= 2 {
            self.sub.basis = DMatrix::identity(p, p);
            return;
        }
        let n = self.sub.rows.len();
        let cols: Vec<(&[f64], i32)> = self.sub.rows[n.saturating_sub(SUBSPACE_WINDOW)..]
            .iter()
            .map(|r| (r.next.as_slice(), r.exp))
            .collect();
        if cols.is_empty() {
            return;
        }
        let mut w = window(&cols, p);
        if k > 0 {
            let q = &self.sub.basis;
            w -= q * (q.transpose() * &w);
        }
        let Some((u, s)) = left_singular(&w) else {
            return;
        };
        let rank = s.len().min(p - k);
        let bulk = s[rank / 2].max(f64::MIN_POSITIVE);
        let limit = rank.div_ceil(2).max(1);
        let standing = s
            .iter()
            .take(limit)
            .take_while(|v| **v > SUBSPACE_GAP * bulk)
            .count();
        let mut chosen: Vec<usize> = (0..standing).collect();
        if force && chosen.is_empty() {
            chosen.push(0);
        }
        if chosen.is_empty() {
            return;
        }
        let mut cols_new: Vec<DVector<f64>> = self
            .sub
            .basis
            .column_iter()
            .map(|c| c.into_owned())
            .collect();
        for j in chosen {
            let mut v = u.column(j).into_owned();
            // Twice Gram-Schmidt against the basis so far.
            for _ in 0..2 {
                for c in &cols_new {
                    let d = c.dot(&v);
                    v -= c * d;
                }
            }
            let nv = v.norm();
            if nv > 1e-8 && nv.is_finite() {
                cols_new.push(v / nv);
            }
        }
        if cols_new.len() > k {
            self.sub.basis = DMatrix::from_columns(&cols_new);
        }
    }

    /// Refits the reduced model from every kept row on the current basis.
    fn rebuild_reduced(&mut self) {
        let (k, r) = (self.subspace_dim(), self.r);
        let mut ls = OnlineLs::new(k + r, k);
        for row in &self.sub.rows {
            let (z, y) = reduced_row(&self.sub.basis, &row.x, &row.next, &row.u);
            let _ = ls.add_row(&z, &y, row.exp);
        }
        self.sub.reduced = Some(ls);
    }

    /// `[M N]` (k x (k + r)) of the reduced fit under the prior `lambda`
    /// (0: the data alone), and its LQR solution for `Q' Q_cost Q`, `R`.
    pub fn reduced_fit(&self, lambda: f64) -> Result<(DMatrix<f64>, DareSolution), AlgorithmError> {
        let ls = self.sub.reduced.as_ref().ok_or(AlgorithmError::Strategy(
            "the subspace learner has no reduced model yet (still in its free response)".into(),
        ))?;
        let theta = ls
            .solve_with_prior(lambda)
            .map_err(|source| AlgorithmError::EpisodeFit {
                episode: 0,
                used: ls.rows(),
                dropped: self.counts.dropped_nonfinite,
                source,
            })?;
        if !theta.iter().all(|v| v.is_finite()) {
            return Err(AlgorithmError::JointRankDeficient {
                rank: 0,
                needed: self.unknowns(),
            });
        }
        let q = &self.sub.basis;
        let q_red = q.transpose() * &self.q_cost * q;
        let q_red = (&q_red + q_red.transpose()) * 0.5;
        let sol =
            lqr_from_theta(&theta, &q_red, &self.r_cost).map_err(AlgorithmError::LearnedGain)?;
        Ok((theta, sol))
    }

    /// The unstable modes of the reduced model `theta = [M N]` that no input
    /// moves: for each eigenvalue `mu` of `M` with `|mu| >= 1`, its left
    /// eigenvector `w` and `|w' N|` against the spread of `w' E_N` over
    /// draws `E` of the fit's error. `None` when every unstable mode
    /// responds. `known`: the fit is already known to have no stabilizing
    /// gain; every unstable mode is then reported with the weakest
    /// response, whatever its level.
    fn unstabilizable(&self, theta: &DMatrix<f64>, known: bool) -> Option<AlgorithmError> {
        let (k, r) = (self.subspace_dim(), self.r);
        let ls = self.sub.reduced.as_ref()?;
        let m = theta.columns(0, k).into_owned();
        let n = theta.columns(k, r).into_owned();
        let schur = nalgebra::linalg::Schur::try_new(m.clone(), f64::EPSILON, 1000)?;
        let mut rng = ChaCha8Rng::seed_from_u64(splitmix(self.seed ^ 0x57ab_0000_0000_0000));
        let mut normal = || -> f64 { StandardNormal.sample(&mut rng) };
        let draws: Vec<DMatrix<f64>> = (0..100)
            .filter_map(|_| ls.error_draw(&mut normal))
            .collect();
        if draws.is_empty() {
            return None;
        }
        let mc = m.map(|v| Complex::new(v, 0.0));
        let nc = n.map(|v| Complex::new(v, 0.0));
        let mut bad = Vec::new();
        let mut worst = f64::INFINITY;
        for mu in schur.complex_eigenvalues().iter() {
            if mu.norm() < 1.0 || (mu.im < 0.0) {
                continue;
            }
            let shifted = &mc - DMatrix::<Complex<f64>>::identity(k, k) * *mu;
            let svd = nalgebra::SVD::try_new(shifted, true, false, f64::EPSILON, 1000)?;
            let u = svd.u?;
            let (imin, _) = svd
                .singular_values
                .iter()
                .enumerate()
                .min_by(|a, b| a.1.total_cmp(b.1))?;
            let w = u.column(imin).into_owned();
            let resp = (w.adjoint() * &nc).norm();
            let spread = (draws
                .iter()
                .map(|e| {
                    let en = e.columns(k, r).map(|v| Complex::new(v, 0.0));
                    (w.adjoint() * en).norm_squared()
                })
                .sum::<f64>()
                / draws.len() as f64)
                .sqrt();
            let stat = resp / spread.max(f64::MIN_POSITIVE);
            if stat < UNSTABILIZABLE_T || known {
                bad.push(if mu.im == 0.0 {
                    format!("{:.3}", mu.re)
                } else {
                    format!("{:.3}{:+.3}i", mu.re, mu.im)
                });
                worst = worst.min(stat);
            }
        }
        if bad.is_empty() {
            return None;
        }
        Some(AlgorithmError::NotStabilizable {
            modes: bad.join(", "),
            k,
            p: self.p,
            r,
            rows: ls.rows(),
            stat: worst,
        })
    }

    /// The `quantile` of `rho(M_s + N_s K)` over draws of the reduced
    /// fit's error (its own generator; Student-t tails as in the full fit).
    fn reduced_confidence(&mut self, theta: &DMatrix<f64>, l_red: &DMatrix<f64>) -> Option<f64> {
        let (k, r) = (self.subspace_dim(), self.r);
        let mut rng = self.confidence_rng();
        let ls = self.sub.reduced.as_ref()?;
        let q =
            super::confidence::rho_quantile(ls, k + r, &self.strategy, &mut rng, theta, |th| {
                let cl = th.columns(0, k) + th.columns(k, r) * l_red;
                spectral_radius(&cl).unwrap_or(f64::INFINITY)
            })?;
        self.last_confidence = Some(q);
        Some(q)
    }

    /// No direction outside the basis stands out of the noise in the
    /// states under the current gain: no missed unstable mode shows.
    fn outside_quiet(&self) -> bool {
        let (p, k) = (self.p, self.subspace_dim());
        if k >= p {
            return true;
        }
        let n = self.sub.rows.len();
        let take = self.seg_rows.min(SUBSPACE_WINDOW).min(n);
        if take < 2 {
            return false;
        }
        let cols: Vec<(&[f64], i32)> = self.sub.rows[n - take..]
            .iter()
            .map(|r| (r.next.as_slice(), r.exp))
            .collect();
        let mut w = window(&cols, p);
        let q = &self.sub.basis;
        w -= q * (q.transpose() * &w);
        let Some((_, s)) = left_singular(&w) else {
            return false;
        };
        let rank = s.len().min(p - k);
        let bulk = s[rank / 2];
        s[0] <= SUBSPACE_GAP * bulk
    }

    /// The confident commit of the reduced model, if it is confident and
    /// the state shows no missed direction.
    fn try_subspace_commit(&mut self, t: u64) -> Option<Decision> {
        if self.reduced_rows() < 3 * self.unknowns() || !self.outside_quiet() {
            return None;
        }
        let (theta, sol) = self.reduced_fit(0.0).ok()?;
        let q = self.reduced_confidence(&theta, &sol.l)?;
        let est = reduced_rho(&theta, &sol.l);
        (q < self.confidence_margin(est)).then(|| self.subspace_commit_with(t, theta, sol, Some(q)))
    }

    /// At the deadline: the reduced model's commit; not confident (or no
    /// fit) means one extension to 2 T, then it commits as it is (or fails).
    fn subspace_commit(&mut self, t: u64) -> Decision {
        let can_extend = t + 1 < 2 * self.cfg.horizon as u64;
        match self.reduced_fit(0.0) {
            Ok((theta, sol)) => {
                let q = self.reduced_confidence(&theta, &sol.l);
                let est = reduced_rho(&theta, &sol.l);
                let confident = q.is_some_and(|q| q < self.confidence_margin(est));
                if !confident && can_extend && self.strategy.commit == Commit::Confidence {
                    return self.subspace_extend();
                }
                self.subspace_commit_with(t, theta, sol, q)
            }
            Err(_) if can_extend => self.subspace_extend(),
            Err(e) => {
                let why = self
                    .sub
                    .reduced
                    .as_ref()
                    .and_then(|ls| ls.solve().ok())
                    .and_then(|th| self.unstabilizable(&th, true))
                    .unwrap_or(e);
                self.fail(why.to_string())
            }
        }
    }

    fn subspace_extend(&mut self) -> Decision {
        self.deadline = 2 * self.cfg.horizon as u64;
        self.counts.extensions += 1;
        Decision::Keep
    }

    fn subspace_commit_with(
        &mut self,
        t: u64,
        theta: DMatrix<f64>,
        sol: DareSolution,
        confidence: Option<f64>,
    ) -> Decision {
        let (p, k, r) = (self.p, self.subspace_dim(), self.r);
        let q = self.sub.basis.clone();
        let estimated_rho = reduced_rho(&theta, &sol.l);
        let margin = self.confidence_margin(estimated_rho);
        let mut theta_hat = DMatrix::zeros(p, p + r);
        theta_hat
            .columns_mut(0, p)
            .copy_from(&(&q * theta.columns(0, k) * q.transpose()));
        theta_hat
            .columns_mut(p, r)
            .copy_from(&(&q * theta.columns(k, r)));
        let l = &sol.l * q.transpose();
        let lifted = DareSolution {
            k: &q * &sol.k * q.transpose(),
            l: l.clone(),
            ..sol
        };
        self.commitment = Some(Commitment {
            theta_hat,
            lqr: lifted,
            estimated_rho,
            confidence_rho: confidence,
            confident: confidence.is_some_and(|c| c < margin),
            step: t,
            rows: self.pooled.rows(),
        });
        self.phase = Phase::Learned;
        self.issue(GainKind::Learned, l, None)
    }
}

/// `rho(M + N K)` of the reduced model `[M N]` (infinite if not computed).
fn reduced_rho(theta: &DMatrix<f64>, l_red: &DMatrix<f64>) -> f64 {
    let k = theta.nrows();
    let r = theta.ncols() - k;
    spectral_radius(&(theta.columns(0, k) + theta.columns(k, r) * l_red)).unwrap_or(f64::INFINITY)
}

/// The reduced row `([Q' x; u], Q' next)`.
fn reduced_row(q: &DMatrix<f64>, x: &[f64], next: &[f64], u: &[f64]) -> (Vec<f64>, Vec<f64>) {
    let k = q.ncols();
    let proj = |v: &[f64]| -> Vec<f64> {
        (0..k)
            .map(|j| q.column(j).iter().zip(v).map(|(a, b)| a * b).sum())
            .collect()
    };
    let mut z = proj(x);
    z.extend_from_slice(u);
    (z, proj(next))
}
