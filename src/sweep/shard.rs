//! A study split across machines: `stabilizer sweep --shard I/N` runs the
//! I-th of N disjoint parts and writes them to a shard file;
//! `stabilizer sweep merge` reads the N files back and makes exactly the
//! result one machine makes (the same records, bit for bit, so the same
//! CSVs, summary and figures).
//!
//! The parts are interleaved (task `t` belongs to shard `t mod N`, the
//! tasks numbered combination-major, then rep) so that every shard gets
//! its share of the long horizons. Every replication draws from its own
//! generator seeded by its coordinates ([`super::replication_seed`]), so
//! where it runs does not change it.
//!
//! A shard file is text: one JSON line ([`ShardHeader`]: the study, its
//! identity, which shard), then a CSV header line and one line per
//! replication with every number in Rust's shortest round-trip form
//! (`inf` and `NaN` included), so reading it back gives the same bits.

use std::path::{Path, PathBuf};
use std::str::FromStr;

use serde::{Deserialize, Serialize};

use super::{Record, SweepConfig, SweepError, SweepResult, assemble};
use crate::sim::Replication;
use crate::system::System;

/// The first field of a shard file's header.
pub const FORMAT: &str = "stabilizer-sweep-shard";
/// The shard file's format version.
pub const VERSION: u32 = 1;
/// The records' CSV header (the line after the JSON header).
const COLUMNS: &str = "task,error,spectral_radius,stabilized,exploded,dropped_rows,redraws,skipped_episodes,failure,peak_log2,steps_to_switch,recoveries,confidence";
/// What a failed replication can say (`sim::Replication::failure`).
const FAILURES: &[&str] = &[
    "episode_unidentifiable",
    "joint_rank_deficient",
    "no_learned_gain",
    "invalid_config",
    "fit_failed",
];

/// Errors of sharding and merging.
#[derive(Debug, thiserror::Error)]
pub enum ShardError {
    #[error(
        "--shard `{0}`: give I/N with 0 <= I < N, e.g. 0/4 (shards count from 0, as Slurm's --array=0-3 and Kubernetes' JOB_COMPLETION_INDEX do)"
    )]
    BadSpec(String),
    #[error(
        "{path}: not a shard of a stabilizer sweep ({why}); give the files or directories `stabilizer sweep --shard I/N --out DIR` wrote"
    )]
    NotAShard { path: String, why: String },
    #[error(
        "{a} and {b} are parts of different studies ({what}); merge the shards of one study only, each made with the same options and the same stabilizer"
    )]
    Mixed { a: String, b: String, what: String },
    #[error(
        "shard {index}/{count} is missing ({have} of {count} given); run `stabilizer sweep` with the same options and --shard {index}/{count}, then merge again"
    )]
    Missing {
        index: usize,
        count: usize,
        have: usize,
    },
    #[error("shard {index}/{count} is given twice: {a} and {b}; give each shard once")]
    Duplicate {
        index: usize,
        count: usize,
        a: String,
        b: String,
    },
    #[error(
        "no shard files (shard-I-of-N.shard) in {0}; give the directory the shards were written to"
    )]
    Empty(String),
    #[error("cannot read {path}: {source}")]
    Io {
        path: String,
        #[source]
        source: std::io::Error,
    },
}

/// One part of a study: the tasks whose index is `index` modulo `count`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Shard {
    pub index: usize,
    pub count: usize,
}

impl Shard {
    /// Whether task `t` is this shard's.
    pub fn takes(&self, t: usize) -> bool {
        t % self.count == self.index
    }

    /// The number of this shard's tasks among `total`.
    pub fn tasks(&self, total: usize) -> usize {
        (total + self.count - 1 - self.index) / self.count
    }

    /// `shard-I-of-N.shard`.
    pub fn file_name(&self) -> String {
        format!("shard-{}-of-{}.shard", self.index, self.count)
    }
}

impl std::fmt::Display for Shard {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}/{}", self.index, self.count)
    }
}

impl FromStr for Shard {
    type Err = ShardError;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let bad = || ShardError::BadSpec(s.to_string());
        let (i, n) = s.split_once('/').ok_or_else(bad)?;
        let index: usize = i.trim().parse().map_err(|_| bad())?;
        let count: usize = n.trim().parse().map_err(|_| bad())?;
        if count == 0 || index >= count {
            return Err(bad());
        }
        Ok(Shard { index, count })
    }
}

/// The first line of a shard file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ShardHeader {
    /// [`FORMAT`].
    pub format: String,
    /// [`VERSION`].
    pub version: u32,
    /// The stabilizer that ran it (shards of different versions are not merged).
    pub stabilizer: String,
    pub shard: usize,
    pub shards: usize,
    /// A digest of the study (options, system, version): equal for every
    /// shard of one study.
    pub study_id: String,
    /// Where the system came from, for people (`the paper's system`, a
    /// path, a random family).
    pub system: String,
    pub config: SweepConfig,
    /// Replications in this file, and in the whole study.
    pub tasks: usize,
    pub total: usize,
    /// Wall time the shard took.
    pub seconds: f64,
}

/// The study's identity: a 64-bit FNV-1a digest of its options, of the
/// system (every matrix entry's bits; none for a random family, whose
/// plants come from the seed) and of this stabilizer's version.
pub fn study_id(config: &SweepConfig, system: &System) -> String {
    let mut text = serde_json::to_string(config).unwrap_or_default();
    if config.random_plants.is_none() {
        text.push_str(&format!("{system:?}"));
    }
    text.push_str(env!("CARGO_PKG_VERSION"));
    let h = text.bytes().fold(0xcbf2_9ce4_8422_2325_u64, |h, b| {
        (h ^ u64::from(b)).wrapping_mul(0x0100_0000_01b3)
    });
    format!("{h:016x}")
}

/// The text of a shard file: the header, then every record of the part.
pub fn render(header: &ShardHeader, records: &[(usize, Record)]) -> String {
    let mut out = serde_json::to_string(header).unwrap_or_default();
    out.push('\n');
    out.push_str(COLUMNS);
    out.push('\n');
    for (t, r) in records {
        let o = &r.outcome;
        let opt = |v: Option<String>| v.unwrap_or_default();
        out.push_str(&format!(
            "{t},{:?},{:?},{},{},{},{},{},{},{:?},{},{},{}\n",
            o.error,
            o.spectral_radius,
            o.stabilized,
            o.exploded,
            o.dropped_rows,
            o.redraws,
            o.skipped_episodes,
            o.failure.unwrap_or(""),
            o.peak_log2,
            opt(o.steps_to_switch.map(|s| s.to_string())),
            o.recoveries,
            opt(o.confidence.map(|c| format!("{c:?}"))),
        ));
    }
    out
}

/// Writes one shard's file into `dir` (created if needed; atomically, so
/// a shard killed mid-write leaves no half file); returns its path.
pub fn write(
    dir: &Path,
    header: &ShardHeader,
    records: &[(usize, Record)],
) -> Result<PathBuf, SweepError> {
    let io = |path: &Path| {
        let path = path.display().to_string();
        move |source| SweepError::Io { path, source }
    };
    std::fs::create_dir_all(dir).map_err(io(dir))?;
    let part = Shard {
        index: header.shard,
        count: header.shards,
    };
    let path = dir.join(part.file_name());
    crate::files::write_private(&path, render(header, records).as_bytes()).map_err(io(&path))?;
    Ok(path)
}

/// One shard file read back.
#[derive(Debug, Clone)]
pub struct ShardFile {
    pub path: PathBuf,
    pub header: ShardHeader,
    pub records: Vec<(usize, Replication)>,
}

/// Parses a shard file's text (`path` names it in errors).
pub fn parse(path: &Path, text: &str) -> Result<ShardFile, ShardError> {
    let not = |why: String| ShardError::NotAShard {
        path: path.display().to_string(),
        why,
    };
    let mut lines = text.lines();
    let head = lines
        .next()
        .ok_or_else(|| not("the file is empty".into()))?;
    let header: ShardHeader = serde_json::from_str(head)
        .map_err(|e| not(format!("its first line is no shard header: {e}")))?;
    if header.format != FORMAT {
        return Err(not(format!("format `{}`, not `{FORMAT}`", header.format)));
    }
    if header.version != VERSION {
        return Err(not(format!(
            "format version {} (this stabilizer reads version {VERSION}): merge with the stabilizer that wrote it",
            header.version
        )));
    }
    if header.shards == 0 || header.shard >= header.shards {
        return Err(not(format!(
            "shard {}/{} is no shard",
            header.shard, header.shards
        )));
    }
    if lines.next() != Some(COLUMNS) {
        return Err(not(
            "its second line is not the records' column header".into()
        ));
    }
    let part = Shard {
        index: header.shard,
        count: header.shards,
    };
    let mut records = Vec::with_capacity(header.tasks);
    for (i, line) in lines.enumerate() {
        let at = |why: String| not(format!("record line {}: {why}", i + 3));
        let (t, r) = parse_record(line).map_err(at)?;
        if t >= header.total || !part.takes(t) {
            return Err(at(format!("task {t} is not one of shard {part}'s")));
        }
        if let Some((prev, _)) = records.last() {
            if t <= *prev {
                return Err(at(format!(
                    "task {t} after task {prev}: the tasks are out of order"
                )));
            }
        }
        records.push((t, r));
    }
    if records.len() != header.tasks || header.tasks != part.tasks(header.total) {
        return Err(not(format!(
            "{} records, the header says {} of the shard's {} (the file was cut short or edited)",
            records.len(),
            header.tasks,
            part.tasks(header.total)
        )));
    }
    Ok(ShardFile {
        path: path.to_path_buf(),
        header,
        records,
    })
}

fn parse_record(line: &str) -> Result<(usize, Replication), String> {
    let f: Vec<&str> = line.split(',').collect();
    if f.len() != 13 {
        return Err(format!("{} fields, not 13", f.len()));
    }
    fn num<T: FromStr>(s: &str, what: &str) -> Result<T, String> {
        s.parse()
            .map_err(|_| format!("`{s}` is not a valid {what}"))
    }
    fn opt<T: FromStr>(s: &str, what: &str) -> Result<Option<T>, String> {
        if s.is_empty() {
            Ok(None)
        } else {
            num(s, what).map(Some)
        }
    }
    let failure = match f[8] {
        "" => None,
        code => Some(
            *FAILURES
                .iter()
                .find(|c| **c == code)
                .ok_or_else(|| format!("unknown failure `{code}`"))?,
        ),
    };
    Ok((
        num(f[0], "task")?,
        Replication {
            error: num(f[1], "error")?,
            spectral_radius: num(f[2], "spectral radius")?,
            stabilized: num(f[3], "true/false")?,
            exploded: num(f[4], "true/false")?,
            dropped_rows: num(f[5], "count")?,
            redraws: num(f[6], "count")?,
            skipped_episodes: num(f[7], "count")?,
            failure,
            peak_log2: num(f[9], "log2 peak")?,
            steps_to_switch: opt(f[10], "step")?,
            recoveries: num(f[11], "count")?,
            confidence: opt(f[12], "confidence")?,
        },
    ))
}

/// The shard files among `paths`: each a file, or a directory whose
/// `shard-*-of-*.shard` files are taken (in name order).
pub fn find(paths: &[PathBuf]) -> Result<Vec<PathBuf>, ShardError> {
    let mut out = Vec::new();
    for p in paths {
        if p.is_dir() {
            let rd = std::fs::read_dir(p).map_err(|source| ShardError::Io {
                path: p.display().to_string(),
                source,
            })?;
            let mut found: Vec<PathBuf> = rd
                .filter_map(|e| e.ok().map(|e| e.path()))
                .filter(|f| {
                    f.file_name()
                        .and_then(|n| n.to_str())
                        .is_some_and(|n| n.starts_with("shard-") && n.ends_with(".shard"))
                })
                .collect();
            if found.is_empty() {
                return Err(ShardError::Empty(p.display().to_string()));
            }
            found.sort();
            out.extend(found);
        } else {
            out.push(p.clone());
        }
    }
    Ok(out)
}

/// Reads and checks the shards at `paths` (files or directories), and
/// makes the study's result: exactly what [`super::run_sweep`] returns
/// for the same options on one machine.
pub fn merge(paths: &[PathBuf]) -> Result<(SweepResult, Vec<ShardFile>), SweepError> {
    let files = find(paths)?;
    let mut shards: Vec<ShardFile> = Vec::new();
    for path in &files {
        let text = std::fs::read_to_string(path).map_err(|source| ShardError::Io {
            path: path.display().to_string(),
            source,
        })?;
        let s = parse(path, &text)?;
        if let Some(first) = shards.first() {
            let (a, b) = (&first.header, &s.header);
            let what = if a.stabilizer != b.stabilizer {
                Some(format!("stabilizer {} and {}", a.stabilizer, b.stabilizer))
            } else if a.shards != b.shards {
                Some(format!("split {} ways and {} ways", a.shards, b.shards))
            } else if a.config != b.config || a.study_id != b.study_id {
                Some(format!(
                    "options or system differ: study {} ({}) and {} ({})",
                    a.study_id, a.system, b.study_id, b.system
                ))
            } else {
                None
            };
            if let Some(what) = what {
                return Err(ShardError::Mixed {
                    a: first.path.display().to_string(),
                    b: path.display().to_string(),
                    what,
                }
                .into());
            }
        }
        if let Some(dup) = shards.iter().find(|o| o.header.shard == s.header.shard) {
            return Err(ShardError::Duplicate {
                index: s.header.shard,
                count: s.header.shards,
                a: dup.path.display().to_string(),
                b: path.display().to_string(),
            }
            .into());
        }
        shards.push(s);
    }
    let first = shards
        .first()
        .ok_or_else(|| ShardError::Empty(format!("{paths:?}")))?;
    let (count, config) = (first.header.shards, first.header.config.clone());
    if let Some(index) = (0..count).find(|i| !shards.iter().any(|s| s.header.shard == *i)) {
        return Err(ShardError::Missing {
            index,
            count,
            have: shards.len(),
        }
        .into());
    }
    let combos = config.combos();
    let total = combos.len() * config.reps;
    if first.header.total != total {
        return Err(ShardError::NotAShard {
            path: first.path.display().to_string(),
            why: format!(
                "its header says {} replications, its options make {total}",
                first.header.total
            ),
        }
        .into());
    }
    let mut all: Vec<Option<Replication>> = vec![None; total];
    for s in &shards {
        for (t, r) in &s.records {
            all[*t] = Some(r.clone());
        }
    }
    let records: Vec<Record> = all
        .into_iter()
        .enumerate()
        .map(|(t, r)| {
            // Every task is some shard's (the shards are all there and each
            // holds exactly its own tasks), so none is None here.
            r.map(|outcome| Record {
                combo: combos[t / config.reps],
                rep: t % config.reps,
                outcome,
            })
        })
        .collect::<Option<Vec<Record>>>()
        .ok_or_else(|| ShardError::NotAShard {
            path: first.path.display().to_string(),
            why: "the shards do not cover every replication".into(),
        })?;
    Ok((assemble(&config, records), shards))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::algorithm::Method;

    fn small() -> SweepConfig {
        SweepConfig {
            methods: vec![Method::Sf, Method::Sp],
            ks: vec![2, 3],
            sigmas: vec![0.5, 1.0],
            horizons: vec![10, 40],
            reps: 5,
            seed: 7,
            ..SweepConfig::default()
        }
    }

    fn header(config: &SweepConfig, part: Shard, tasks: usize) -> ShardHeader {
        ShardHeader {
            format: FORMAT.into(),
            version: VERSION,
            stabilizer: env!("CARGO_PKG_VERSION").into(),
            shard: part.index,
            shards: part.count,
            study_id: study_id(config, &System::paper()),
            system: "the paper's system".into(),
            config: config.clone(),
            tasks,
            total: config.total(),
            seconds: 0.0,
        }
    }

    #[test]
    fn shard_specs_count_from_zero_and_bad_ones_say_how() {
        assert_eq!(
            "1/4".parse::<Shard>().unwrap(),
            Shard { index: 1, count: 4 }
        );
        for bad in ["4/4", "1", "a/4", "0/0", "-1/3"] {
            let e = bad.parse::<Shard>().unwrap_err().to_string();
            assert!(e.contains("0 <= I < N"), "{bad}: {e}");
        }
    }

    #[test]
    fn the_shards_split_every_task_once() {
        for count in 1..7 {
            for total in [0, 1, 5, 17, 96] {
                let mut seen = vec![0; total];
                for index in 0..count {
                    let s = Shard { index, count };
                    let mine: Vec<usize> = (0..total).filter(|t| s.takes(*t)).collect();
                    assert_eq!(mine.len(), s.tasks(total));
                    for t in mine {
                        seen[t] += 1;
                    }
                }
                assert!(seen.iter().all(|&n| n == 1));
            }
        }
    }

    /// Three shards written and merged are the one-machine result, bit for
    /// bit, including infinite errors and missing steps.
    #[test]
    fn three_shards_merged_are_the_whole_study_bit_for_bit() {
        let cfg = small();
        let whole = super::super::run_sweep(&System::paper(), &cfg, &|| {}).unwrap();
        let dir = tempfile::tempdir().unwrap();
        for index in 0..3 {
            let part = Shard { index, count: 3 };
            let recs = super::super::run_part(&System::paper(), &cfg, part, &|| {}).unwrap();
            write(dir.path(), &header(&cfg, part, recs.len()), &recs).unwrap();
        }
        let (merged, files) = merge(&[dir.path().to_path_buf()]).unwrap();
        assert_eq!(files.len(), 3);
        // Debug prints every f64 exactly (and NaN equals NaN there).
        assert_eq!(
            format!("{:?}", merged.records),
            format!("{:?}", whole.records)
        );
        assert_eq!(
            format!("{:?}", merged.summaries),
            format!("{:?}", whole.summaries)
        );
        assert!(merged.records.iter().any(|r| !r.outcome.stabilized));
    }

    #[test]
    fn a_missing_a_doubled_or_a_foreign_shard_is_refused_by_name() {
        let cfg = small();
        let dir = tempfile::tempdir().unwrap();
        let mut paths = Vec::new();
        for index in [0, 2] {
            let part = Shard { index, count: 3 };
            let recs = super::super::run_part(&System::paper(), &cfg, part, &|| {}).unwrap();
            paths.push(write(dir.path(), &header(&cfg, part, recs.len()), &recs).unwrap());
        }
        let e = merge(&[dir.path().to_path_buf()]).unwrap_err().to_string();
        assert!(e.contains("shard 1/3 is missing"), "{e}");
        let e = merge(&[paths[0].clone(), paths[0].clone()])
            .unwrap_err()
            .to_string();
        assert!(e.contains("given twice"), "{e}");
        // Another seed: another study.
        let other = SweepConfig {
            seed: 8,
            ..cfg.clone()
        };
        let part = Shard { index: 1, count: 3 };
        let recs = super::super::run_part(&System::paper(), &other, part, &|| {}).unwrap();
        let odir = tempfile::tempdir().unwrap();
        let op = write(odir.path(), &header(&other, part, recs.len()), &recs).unwrap();
        let e = merge(&[paths[0].clone(), op.clone(), paths[1].clone()])
            .unwrap_err()
            .to_string();
        assert!(e.contains("different studies"), "{e}");
        // A file cut short.
        let text = std::fs::read_to_string(&op).unwrap();
        let cut: String = text.lines().take(4).map(|l| format!("{l}\n")).collect();
        let e = parse(&op, &cut).unwrap_err().to_string();
        assert!(e.contains("cut short"), "{e}");
        let e = parse(&op, "hello\n").unwrap_err().to_string();
        assert!(e.contains("not a shard"), "{e}");
    }
}
