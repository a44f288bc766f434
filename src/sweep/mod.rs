//! The Monte Carlo study of the paper's section IV: every combination of
//! method, k, sigma and horizon T, `reps` replications each, in parallel.
//!
//! Each replication draws from its own generator, seeded from the sweep seed
//! and the replication's coordinates, so results are identical for a given
//! seed whatever the number of threads or the order of execution.

pub mod shard;

use std::io::Write;
use std::path::Path;

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;

use crate::algorithm::{AlgorithmError, LearnerConfig, Method, min_episodes};
use crate::family::RandomFamily;
use crate::learn::Strategy;
use crate::sim::{Replication, run_learning};
use crate::system::System;

/// What to sweep over.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct SweepConfig {
    pub methods: Vec<Method>,
    /// Exploration / estimator / commit combinations to run each method
    /// with (`ce` ignores them and runs once).
    pub strategies: Vec<Strategy>,
    pub ks: Vec<usize>,
    pub sigmas: Vec<f64>,
    pub horizons: Vec<usize>,
    pub reps: usize,
    pub seed: u64,
    /// Instead of the one system: replication `rep` of every combination
    /// runs on the family's plant drawn with [`plant_seed`]`(seed, rep)`.
    pub random_plants: Option<RandomFamily>,
}

impl Default for SweepConfig {
    /// The paper's study: both methods, k = 2..5, a too-small, a moderate
    /// and a too-large sigma, T from 10 to 1000, 100 replications.
    fn default() -> Self {
        SweepConfig {
            methods: vec![Method::Sf, Method::Sp],
            strategies: vec![Strategy::paper()],
            ks: vec![2, 3, 4, 5],
            sigmas: vec![0.01, 1.0, 100.0],
            horizons: vec![10, 20, 30, 50, 75, 100, 150, 200, 300, 500, 750, 1000],
            reps: 100,
            seed: 2019,
            random_plants: None,
        }
    }
}

/// Errors of the sweep as a whole.
#[derive(Debug, thiserror::Error)]
pub enum SweepError {
    #[error("{0}")]
    Config(String),
    #[error(transparent)]
    Algorithm(#[from] AlgorithmError),
    #[error("cannot write {path}: {source}; check that the output directory is writable")]
    Io {
        path: String,
        #[source]
        source: std::io::Error,
    },
    #[error("cannot draw {path}: {message}")]
    Plot { path: String, message: String },
    #[error(transparent)]
    Shard(#[from] shard::ShardError),
}

/// One combination of parameters.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Combo {
    pub method: Method,
    pub strategy: Strategy,
    pub k: usize,
    pub sigma: f64,
    pub horizon: usize,
}

/// One replication's coordinates and outcome.
#[derive(Debug, Clone, PartialEq)]
pub struct Record {
    pub combo: Combo,
    pub rep: usize,
    pub outcome: Replication,
}

/// Per-combination statistics.
#[derive(Debug, Clone, PartialEq)]
pub struct Summary {
    pub combo: Combo,
    pub reps: usize,
    pub frac_stabilized: f64,
    pub frac_exploded: f64,
    /// Quartiles of the error (failed fits count as infinite error).
    pub error_q1: f64,
    pub error_median: f64,
    pub error_q3: f64,
    /// Median and largest log2 of the peak state norm.
    pub peak_log2_median: f64,
    pub peak_log2_max: f64,
    /// Median steps to the learned gain (failures count as infinite).
    pub steps_median: f64,
}

impl Combo {
    /// `SF`, `SP bounded/pooled/confidence`, `CE`: the learner as a person names it.
    pub fn learner(&self) -> String {
        let m = self.method.name().to_uppercase();
        if self.method == Method::Ce || self.strategy.is_paper() {
            m
        } else {
            format!("{m} {}", self.strategy.label())
        }
    }
}

/// All records and summaries of one sweep.
#[derive(Debug, Clone)]
pub struct SweepResult {
    pub config: SweepConfig,
    pub records: Vec<Record>,
    pub summaries: Vec<Summary>,
}

impl SweepConfig {
    /// Every combination, in a fixed order.
    pub fn combos(&self) -> Vec<Combo> {
        let mut out = Vec::new();
        for &method in &self.methods {
            // The baseline ignores the strategy: it runs once.
            let strategies = if method == Method::Ce {
                &self.strategies[..self.strategies.len().min(1)]
            } else {
                &self.strategies[..]
            };
            for &strategy in strategies {
                for &k in &self.ks {
                    for &sigma in &self.sigmas {
                        for &horizon in &self.horizons {
                            out.push(Combo {
                                method,
                                strategy,
                                k,
                                sigma,
                                horizon,
                            });
                        }
                    }
                }
            }
        }
        out
    }

    /// Total replications.
    pub fn total(&self) -> usize {
        self.combos().len() * self.reps
    }

    /// Checks the lists before any work starts.
    pub fn validate(&self, system: &System) -> Result<(), SweepError> {
        let empty =
            |name: &str| SweepError::Config(format!("--{name} is empty; give at least one value"));
        if self.methods.is_empty() {
            return Err(empty("methods"));
        }
        if self.strategies.is_empty() {
            return Err(SweepError::Config(
                "no valid combination of --exploration, --estimator and --commit; give at least one".into(),
            ));
        }
        for s in &self.strategies {
            s.validate()?;
        }
        if self.ks.is_empty() {
            return Err(empty("k"));
        }
        if self.sigmas.is_empty() {
            return Err(empty("sigma"));
        }
        if self.horizons.is_empty() {
            return Err(empty("horizons"));
        }
        if self.reps == 0 {
            return Err(SweepError::Config(
                "--reps is 0; give at least 1 replication".into(),
            ));
        }
        let (p, r) = (system.p(), system.r_dim());
        let min_k = min_episodes(p, r);
        if let Some(&k) = self.ks.iter().find(|&&k| k < min_k) {
            return Err(AlgorithmError::TooFewEpisodes { k, p, r, min_k }.into());
        }
        if let Some(&s) = self.sigmas.iter().find(|s| !(s.is_finite() && **s > 0.0)) {
            return Err(AlgorithmError::BadSigma(s).into());
        }
        let kmax = self.ks.iter().copied().max().unwrap_or(1);
        if let Some(&t) = self.horizons.iter().find(|&&t| t < kmax) {
            return Err(AlgorithmError::HorizonTooShort {
                horizon: t,
                k: kmax,
            }
            .into());
        }
        Ok(())
    }
}

/// The generator seed of one replication, from the sweep seed and its
/// coordinates (SplitMix64 finalizer over the mixed words). The strategy
/// is not among them: every strategy meets the same plant noise and draws
/// (common random numbers), and the paper's seeds never change.
pub fn replication_seed(seed: u64, combo: &Combo, rep: usize) -> u64 {
    let words = [
        seed,
        combo.method as u64,
        combo.k as u64,
        combo.sigma.to_bits(),
        combo.horizon as u64,
        rep as u64,
    ];
    words
        .iter()
        .fold(0x9e37_79b9_7f4a_7c15_u64, |h, &w| splitmix(h ^ splitmix(w)))
}

use crate::math::{quantile, splitmix64 as splitmix};

/// The seed replication `rep` draws its plant of a random family with:
/// the same for every combination (method, strategy, k, sigma, T), so all
/// of them meet the same plants.
pub fn plant_seed(seed: u64, rep: usize) -> u64 {
    splitmix(splitmix(seed ^ 0x706c_616e_7473_0000) ^ splitmix(rep as u64))
}

/// Runs the sweep in parallel on rayon's pool; `progress` is called once
/// per finished replication (from any thread). With
/// [`SweepConfig::random_plants`], `system` is ignored.
pub fn run_sweep(
    system: &System,
    config: &SweepConfig,
    progress: &(dyn Fn() + Sync),
) -> Result<SweepResult, SweepError> {
    let records = run_tasks(system, config, None, progress)?;
    Ok(assemble(
        config,
        records.into_iter().map(|(_, r)| r).collect(),
    ))
}

/// The replications of one shard ([`shard::Shard`]: every task whose index
/// is `index` modulo `count`), each with its task index
/// (`combination * reps + rep`).
pub fn run_part(
    system: &System,
    config: &SweepConfig,
    part: shard::Shard,
    progress: &(dyn Fn() + Sync),
) -> Result<Vec<(usize, Record)>, SweepError> {
    run_tasks(system, config, Some(part), progress)
}

/// The system the study's validation uses: the family's first plant, or
/// `system`.
fn study_system(system: &System, config: &SweepConfig) -> Result<System, SweepError> {
    let s = match &config.random_plants {
        Some(f) => {
            f.validate().map_err(SweepError::Config)?;
            f.draw(plant_seed(config.seed, 0))
        }
        None => system.clone(),
    };
    config.validate(&s)?;
    Ok(s)
}

fn run_tasks(
    system: &System,
    config: &SweepConfig,
    part: Option<shard::Shard>,
    progress: &(dyn Fn() + Sync),
) -> Result<Vec<(usize, Record)>, SweepError> {
    let system = &study_system(system, config)?;
    let combos = config.combos();
    let tasks: Vec<(usize, usize, usize)> = (0..combos.len())
        .flat_map(|c| (0..config.reps).map(move |rep| (c * config.reps + rep, c, rep)))
        .filter(|&(t, _, _)| part.is_none_or(|p| p.takes(t)))
        .collect();
    let records: Result<Vec<(usize, Record)>, AlgorithmError> = tasks
        .par_iter()
        .map(|&(t, c, rep)| {
            let combo = combos[c];
            let drawn;
            let system = match &config.random_plants {
                Some(f) => {
                    drawn = f.draw(plant_seed(config.seed, rep));
                    &drawn
                }
                None => system,
            };
            let mut rng = ChaCha8Rng::seed_from_u64(replication_seed(config.seed, &combo, rep));
            let cfg = LearnerConfig {
                method: combo.method,
                episodes: combo.k,
                sigma: combo.sigma,
                horizon: combo.horizon,
                noise_floor: system.noise_std,
            };
            let outcome = run_learning(system, cfg, &combo.strategy, &mut rng)?;
            progress();
            Ok((
                t,
                Record {
                    combo,
                    rep,
                    outcome,
                },
            ))
        })
        .collect();
    Ok(records?)
}

/// The study's result from all of its records, in task order
/// (combination-major, then rep): the summaries of each combination.
fn assemble(config: &SweepConfig, records: Vec<Record>) -> SweepResult {
    let summaries = config
        .combos()
        .iter()
        .enumerate()
        .map(|(c, combo)| summarize(*combo, &records[c * config.reps..(c + 1) * config.reps]))
        .collect();
    SweepResult {
        config: config.clone(),
        records,
        summaries,
    }
}

fn summarize(combo: Combo, records: &[Record]) -> Summary {
    let n = records.len();
    let mut errors: Vec<f64> = records.iter().map(|r| r.outcome.error).collect();
    errors.sort_by(f64::total_cmp);
    let stabilized = records.iter().filter(|r| r.outcome.stabilized).count();
    let exploded = records.iter().filter(|r| r.outcome.exploded).count();
    let mut peaks: Vec<f64> = records.iter().map(|r| r.outcome.peak_log2).collect();
    peaks.sort_by(f64::total_cmp);
    let mut steps: Vec<f64> = records
        .iter()
        .map(|r| {
            r.outcome
                .steps_to_switch
                .map_or(f64::INFINITY, |s| s as f64)
        })
        .collect();
    steps.sort_by(f64::total_cmp);
    Summary {
        combo,
        reps: n,
        frac_stabilized: stabilized as f64 / n as f64,
        frac_exploded: exploded as f64 / n as f64,
        error_q1: quantile(&errors, 0.25),
        error_median: quantile(&errors, 0.5),
        error_q3: quantile(&errors, 0.75),
        peak_log2_median: quantile(&peaks, 0.5),
        peak_log2_max: peaks.last().copied().unwrap_or(f64::NAN),
        steps_median: quantile(&steps, 0.5),
    }
}

impl SweepResult {
    /// The summary of one combination of a method and a strategy.
    pub fn summary_for(
        &self,
        method: Method,
        strategy: &Strategy,
        k: usize,
        sigma: f64,
        horizon: usize,
    ) -> Option<&Summary> {
        self.find(method, Some(strategy), k, sigma, horizon)
    }

    /// The summary of one combination (the first strategy that matches).
    pub fn summary(
        &self,
        method: Method,
        k: usize,
        sigma: f64,
        horizon: usize,
    ) -> Option<&Summary> {
        self.find(method, None, k, sigma, horizon)
    }

    /// The first summary of `method` at (k, sigma, horizon) under
    /// `strategy` (any if `None`; the CE baseline has no strategy).
    fn find(
        &self,
        method: Method,
        strategy: Option<&Strategy>,
        k: usize,
        sigma: f64,
        horizon: usize,
    ) -> Option<&Summary> {
        self.summaries.iter().find(|s| {
            s.combo.method == method
                && (method == Method::Ce || strategy.is_none_or(|st| s.combo.strategy == *st))
                && s.combo.k == k
                && s.combo.sigma == sigma
                && s.combo.horizon == horizon
        })
    }

    /// Writes `replications.csv` and `summary.csv` into `dir` (created if needed).
    pub fn write_csv(&self, dir: &Path) -> Result<(), SweepError> {
        let io = |path: &Path| {
            let path = path.display().to_string();
            move |source| SweepError::Io { path, source }
        };
        std::fs::create_dir_all(dir).map_err(io(dir))?;
        let path = dir.join("replications.csv");
        let mut f = std::io::BufWriter::new(std::fs::File::create(&path).map_err(io(&path))?);
        let mut text = String::from(
            "method,k,sigma,T,rep,error,spectral_radius,stabilized,exploded,dropped_rows,skipped_episodes,redraws,failure,exploration,estimator,commit,peak_norm,steps_to_switch,recoveries,confidence\n",
        );
        for r in &self.records {
            let o = &r.outcome;
            let (expl, est, commit) = strategy_columns(&r.combo);
            text.push_str(&format!(
                "{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{}\n",
                r.combo.method,
                r.combo.k,
                r.combo.sigma,
                r.combo.horizon,
                r.rep,
                num(o.error),
                num(o.spectral_radius),
                o.stabilized,
                o.exploded,
                o.dropped_rows,
                o.skipped_episodes,
                o.redraws,
                o.failure.unwrap_or(""),
                expl,
                est,
                commit,
                pow2_sci(o.peak_log2),
                o.steps_to_switch.map(|s| s.to_string()).unwrap_or_default(),
                o.recoveries,
                o.confidence.map(num).unwrap_or_default()
            ));
        }
        f.write_all(text.as_bytes())
            .and_then(|_| f.flush())
            .map_err(io(&path))?;
        let path = dir.join("summary.csv");
        let mut text = String::from(
            "method,k,sigma,T,reps,frac_stabilized,frac_exploded,error_q1,error_median,error_q3,exploration,estimator,commit,peak_norm_median,peak_norm_max,steps_median\n",
        );
        for s in &self.summaries {
            let (expl, est, commit) = strategy_columns(&s.combo);
            text.push_str(&format!(
                "{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{}\n",
                s.combo.method,
                s.combo.k,
                s.combo.sigma,
                s.combo.horizon,
                s.reps,
                s.frac_stabilized,
                s.frac_exploded,
                num(s.error_q1),
                num(s.error_median),
                num(s.error_q3),
                expl,
                est,
                commit,
                pow2_sci(s.peak_log2_median),
                pow2_sci(s.peak_log2_max),
                num(s.steps_median)
            ));
        }
        std::fs::write(&path, text).map_err(io(&path))?;
        Ok(())
    }

    /// The distinct learners (method and strategy) in sweep order.
    fn learners(&self) -> Vec<(Method, Strategy)> {
        let mut out: Vec<(Method, Strategy)> = Vec::new();
        for c in &self.summaries {
            if !out
                .iter()
                .any(|(m, s)| *m == c.combo.method && *s == c.combo.strategy)
            {
                out.push((c.combo.method, c.combo.strategy));
            }
        }
        out
    }

    /// A table a person can read at a glance: per learner, k and sigma, the
    /// stabilized percentage and median error at each horizon.
    pub fn render_summary(&self) -> String {
        let cfg = &self.config;
        let mut out = String::new();
        out.push_str(&format!(
            "{} replications ({} per combination), seed {}{}\n",
            self.records.len(),
            cfg.reps,
            cfg.seed,
            cfg.random_plants
                .map(|f| format!(", random plants {f} (one per replication)"))
                .unwrap_or_default()
        ));
        out.push_str("cells: % stabilized / median ||theta_hat - theta0||_2  (! = some states left f64 range)\n");
        let learners = self.learners();
        let label = |m: Method, s: Strategy| {
            Combo {
                method: m,
                strategy: s,
                k: 0,
                sigma: 0.0,
                horizon: 0,
            }
            .learner()
        };
        let w = learners
            .iter()
            .map(|&(m, s)| label(m, s).len())
            .max()
            .unwrap_or(4)
            .max(4);
        let mut header = format!("{:<w$} {:>2} {:>8} |", "", "k", "sigma");
        for t in &cfg.horizons {
            header.push_str(&format!(" {:>12}", format!("T={t}")));
        }
        out.push_str(&header);
        out.push('\n');
        for &(m, strategy) in &learners {
            for &k in &cfg.ks {
                for &sigma in &cfg.sigmas {
                    let mut line = format!("{:<w$} {:>2} {:>8} |", label(m, strategy), k, sigma);
                    for &t in &cfg.horizons {
                        let cell = match self.summary_for(m, &strategy, k, sigma, t) {
                            Some(s) => format!(
                                "{}{:>3.0}%/{}",
                                if s.frac_exploded > 0.0 { "!" } else { " " },
                                100.0 * s.frac_stabilized,
                                short(s.error_median)
                            ),
                            None => "-".into(),
                        };
                        line.push_str(&format!(" {cell:>12}"));
                    }
                    out.push_str(&line);
                    out.push('\n');
                }
            }
        }
        out
    }

    /// The method table (docs/guide/learners.md): per combination, % stabilized, median
    /// error, median and max peak ||x||, median steps to the learned gain.
    pub fn render_methods(&self) -> String {
        let w = self
            .summaries
            .iter()
            .map(|s| s.combo.learner().len())
            .max()
            .unwrap_or(7)
            .max(7);
        let mut out = format!(
            "{:<w$} {:>2} {:>6} {:>5} | {:>6} {:>8} {:>9} {:>9} {:>6}\n",
            "learner", "k", "sigma", "T", "stab.", "med.err", "med.peak", "max.peak", "steps"
        );
        for s in &self.summaries {
            out.push_str(&format!(
                "{:<w$} {:>2} {:>6} {:>5} | {:>5.1}% {:>8} {:>9} {:>9} {:>6}\n",
                s.combo.learner(),
                s.combo.k,
                s.combo.sigma,
                s.combo.horizon,
                100.0 * s.frac_stabilized,
                short(s.error_median),
                pow2_sci_short(s.peak_log2_median),
                pow2_sci_short(s.peak_log2_max),
                if s.steps_median.is_finite() {
                    format!("{:.0}", s.steps_median)
                } else {
                    "inf".into()
                }
            ));
        }
        out
    }
}

/// The exploration, estimator and commit columns of a combination
/// (`open-loop,pooled,schedule` for the baseline).
fn strategy_columns(c: &Combo) -> (&'static str, &'static str, &'static str) {
    if c.method == Method::Ce {
        ("open-loop", "pooled", "schedule")
    } else {
        (
            c.strategy.exploration.name(),
            c.strategy.estimator.name(),
            c.strategy.commit.name(),
        )
    }
}

/// `2^l2` in scientific notation, also past f64's range (`1.234e400`).
pub fn pow2_sci(l2: f64) -> String {
    if !l2.is_finite() {
        return if l2 < 0.0 { "0".into() } else { "inf".into() };
    }
    let l10 = l2 * std::f64::consts::LOG10_2;
    let mut e = l10.floor();
    let mut m = 10f64.powf(l10 - e);
    if m >= 9.9995 {
        m /= 10.0;
        e += 1.0;
    }
    format!("{m:.3}e{e}")
}

fn pow2_sci_short(l2: f64) -> String {
    if !l2.is_finite() {
        return if l2 < 0.0 { "0".into() } else { "inf".into() };
    }
    format!("1e{:.1}", l2 * std::f64::consts::LOG10_2)
}

fn num(x: f64) -> String {
    if x.is_finite() {
        format!("{x}")
    } else {
        "inf".into()
    }
}

fn short(x: f64) -> String {
    if !x.is_finite() {
        "inf".into()
    } else if x >= 100.0 {
        format!("{x:.0}")
    } else if x >= 0.01 {
        format!("{x:.3}")
    } else {
        format!("{x:.1e}")
    }
}
