//! The `stabilizer` command line, run as a user would.

use std::path::Path;
use std::process::{Command, Output};

fn stabilizer(args: &[&str], threads: Option<&str>) -> Output {
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_stabilizer"));
    cmd.args(args);
    if let Some(t) = threads {
        cmd.env("RAYON_NUM_THREADS", t);
    }
    cmd.output().expect("stabilizer binary runs")
}

fn text(b: &[u8]) -> String {
    String::from_utf8_lossy(b).into_owned()
}

#[test]
fn lqr_json_is_one_object_with_k_l_and_spectral_radius() {
    let out = stabilizer(&["lqr", "--json"], None);
    assert!(out.status.success(), "{}", text(&out.stderr));
    let v: serde_json::Value =
        serde_json::from_slice(&out.stdout).expect("stdout is exactly one JSON value");
    let k = v["k"].as_array().unwrap();
    let l = v["l"].as_array().unwrap();
    assert_eq!(k.len(), 3);
    assert_eq!(l.len(), 3);
    assert!((l[0][0].as_f64().unwrap() - 0.45).abs() < 0.01);
    let rho = v["spectral_radius"].as_f64().unwrap();
    assert!((rho - 0.51).abs() < 0.01);
    let human = stabilizer(&["lqr"], None);
    assert!(text(&human.stdout).contains("0.5096"));
}

#[test]
fn bad_system_files_fail_with_the_key_named() {
    let dir = tempfile::tempdir().unwrap();
    let cases = [
        (
            "unknown.toml",
            "a = [[1.1]]\nb = [[1.0]]\nq = [[1.0]]\nr = [[1.0]]\nbogus = 1\n",
            "bogus",
        ),
        (
            "shape.toml",
            "a = [[1.1, 0.0]]\nb = [[1.0]]\nq = [[1.0]]\nr = [[1.0]]\n",
            "`a`",
        ),
        (
            "asym.toml",
            "a = [[1.1, 0.0], [0.0, 0.5]]\nb = [[1.0], [0.0]]\nq = [[1.0, 0.2], [0.0, 1.0]]\nr = [[1.0]]\n",
            "not symmetric",
        ),
        (
            "pd.toml",
            "a = [[1.1]]\nb = [[1.0]]\nq = [[1.0]]\nr = [[0.0]]\n",
            "`r`",
        ),
        (
            "nan.toml",
            "a = [[nan]]\nb = [[1.0]]\nq = [[1.0]]\nr = [[1.0]]\n",
            "finite",
        ),
        (
            "missing.toml",
            "a = [[1.1]]\nb = [[1.0]]\nq = [[1.0]]\n",
            "`r`",
        ),
        ("syntax.toml", "a = [[1.1]\n", "not valid"),
    ];
    for (name, body, needle) in cases {
        let path = dir.path().join(name);
        std::fs::write(&path, body).unwrap();
        let out = stabilizer(&["lqr", "--system", path.to_str().unwrap()], None);
        assert_eq!(out.status.code(), Some(1), "{name} must fail");
        let err = text(&out.stderr);
        assert!(
            err.contains(needle),
            "{name}: {err:?} should mention {needle}"
        );
        assert!(!err.contains("panicked"), "{name}: {err}");
    }
    let out = stabilizer(&["lqr", "--system", "/nonexistent/system.toml"], None);
    assert_eq!(out.status.code(), Some(1));
    assert!(text(&out.stderr).contains("/nonexistent/system.toml"));
}

#[test]
fn unstabilizable_system_is_a_clear_error() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("unstab.toml");
    std::fs::write(&path, "a = [[0.5, 0.0], [0.0, 1.5]]\nb = [[1.0], [0.0]]\nq = [[1.0, 0.0], [0.0, 1.0]]\nr = [[1.0]]\n").unwrap();
    let out = stabilizer(&["lqr", "--system", path.to_str().unwrap()], None);
    assert_eq!(out.status.code(), Some(1));
    assert!(
        text(&out.stderr).contains("stabiliz"),
        "{}",
        text(&out.stderr)
    );
}

#[test]
fn sweep_rejects_too_few_episodes() {
    let out = stabilizer(
        &[
            "sweep",
            "--k",
            "1,4",
            "--reps",
            "1",
            "--out",
            "/tmp/never-written",
        ],
        None,
    );
    assert_eq!(out.status.code(), Some(1));
    assert!(
        text(&out.stderr).contains("k >= 1 + ceil(r/p)"),
        "{}",
        text(&out.stderr)
    );
}

fn run_small_sweep(dir: &Path, threads: &str) -> String {
    let out = stabilizer(
        &[
            "sweep",
            "--methods",
            "sf,sp",
            "--k",
            "2,3,4,5",
            "--sigma",
            "0.1,1",
            "--horizons",
            "20,100",
            "--reps",
            "8",
            "--seed",
            "42",
            "--out",
            dir.to_str().unwrap(),
        ],
        Some(threads),
    );
    assert!(out.status.success(), "{}", text(&out.stderr));
    std::fs::read_to_string(dir.join("replications.csv")).unwrap()
}

#[test]
fn sweep_writes_csvs_and_figures_deterministically_for_any_thread_count() {
    let a = tempfile::tempdir().unwrap();
    let b = tempfile::tempdir().unwrap();
    let one = run_small_sweep(a.path(), "1");
    let two = run_small_sweep(b.path(), "2");
    assert_eq!(one, two, "results must not depend on the thread count");
    let mut lines = one.lines();
    assert!(
        lines
            .next()
            .unwrap()
            .starts_with("method,k,sigma,T,rep,error,spectral_radius,stabilized,exploded")
    );
    assert_eq!(lines.count(), 2 * 4 * 2 * 2 * 8);
    let summary = std::fs::read_to_string(a.path().join("summary.csv")).unwrap();
    assert_eq!(summary.lines().count(), 1 + 2 * 4 * 2 * 2);
    for f in [
        "fig1_rho_vs_error.png",
        "fig2_sf_error.png",
        "fig3_sf_stabilized.png",
        "fig4_sp_error.png",
        "fig5_sp_stabilized.png",
    ] {
        let bytes = std::fs::read(a.path().join(f)).unwrap();
        assert!(
            bytes.len() > 10_000 && bytes.starts_with(b"\x89PNG"),
            "{f} is a real PNG"
        );
    }
}

/// A run whose configuration cannot work is refused before any process
/// starts: one line naming the cause, exit code 2, no run directory.
#[test]
fn run_refuses_a_bad_configuration_before_starting_anything() {
    let runs = tempfile::tempdir().unwrap();
    let cases: [(&[&str], &str); 4] = [
        (&["--episodes", "1"], "k >= 1 + ceil(r/p)"),
        (&["--horizon", "3"], "horizon T = 3"),
        (
            &["--system", "/missing/system.toml"],
            "/missing/system.toml",
        ),
        (&["--sigma", "0"], "sigma"),
    ];
    for (i, (flags, needle)) in cases.into_iter().enumerate() {
        let run_dir = runs.path().join(format!("run{i}"));
        let mut args = vec![
            "run",
            "--loop",
            "refused",
            "--run-dir",
            run_dir.to_str().unwrap(),
        ];
        args.extend_from_slice(flags);
        let out = stabilizer(&args, None);
        let err = text(&out.stderr);
        assert_eq!(out.status.code(), Some(2), "{flags:?}: {err}");
        assert!(
            err.contains(needle),
            "{flags:?}: {err:?} should name {needle}"
        );
        assert!(err.contains("nothing was started"), "{err}");
        assert_eq!(err.trim_end().lines().count(), 1, "one line: {err:?}");
        assert!(
            !err.contains("[estimator] ")
                && !err.contains("[run]")
                && !err.contains("starting loop"),
            "no process ran: {err}"
        );
        assert!(out.stdout.is_empty());
        assert!(
            !run_dir.exists(),
            "{flags:?}: the run directory was not created"
        );
    }
}

/// The learners and the baseline side by side in one sweep: every valid
/// strategy runs on the same seeds, invalid ones are skipped with the
/// reason, and the CSV carries the strategy, the peak and the steps.
#[test]
fn sweep_compares_strategies_and_the_baseline() {
    let dir = tempfile::tempdir().unwrap();
    let out = stabilizer(
        &[
            "sweep",
            "--methods",
            "sf,ce",
            "--exploration",
            "paper,bounded",
            "--estimator",
            "pooled",
            "--commit",
            "confidence",
            "--k",
            "4",
            "--sigma",
            "1",
            "--horizons",
            "50",
            "--reps",
            "4",
            "--no-plots",
            "--out",
            dir.path().to_str().unwrap(),
        ],
        None,
    );
    let err = text(&out.stderr);
    assert!(out.status.success(), "{err}");
    assert!(
        err.contains("skipping paper/pooled/confidence") && err.contains("bounded exploration"),
        "{err}"
    );
    let csv = std::fs::read_to_string(dir.path().join("replications.csv")).unwrap();
    let mut lines = csv.lines();
    let header: Vec<&str> = lines.next().unwrap().split(',').collect();
    let col = |name: &str| header.iter().position(|h| *h == name).unwrap();
    let rows: Vec<Vec<&str>> = lines.map(|l| l.split(',').collect()).collect();
    // SF with the one valid strategy, and the baseline once.
    assert_eq!(rows.len(), 4 + 4);
    for row in &rows {
        let peak: f64 = row[col("peak_norm")].parse().unwrap();
        assert!(peak > 0.0, "{row:?}");
        match row[col("method")] {
            "sf" => {
                assert_eq!(row[col("exploration")], "bounded");
                assert_eq!(row[col("commit")], "confidence");
                assert!(!row[col("confidence")].is_empty(), "{row:?}");
            }
            "ce" => assert_eq!(row[col("exploration")], "open-loop"),
            other => panic!("unexpected method {other}"),
        }
    }
    // The live loop refuses the offline baseline before starting anything.
    let run_dir = dir.path().join("run");
    let out = stabilizer(
        &[
            "run",
            "--method",
            "ce",
            "--loop",
            "ce",
            "--run-dir",
            run_dir.to_str().unwrap(),
        ],
        None,
    );
    assert_eq!(out.status.code(), Some(2), "{}", text(&out.stderr));
    assert!(
        text(&out.stderr).contains("baseline"),
        "{}",
        text(&out.stderr)
    );
}

/// `sweep --shard I/N` on (here) one machine, then `sweep merge`: the
/// paper's whole study (28 800 replications, the default options) split
/// 4 ways gives the same replications.csv, summary.csv and figures as the
/// unsharded sweep, byte for byte; each shard reports its progress on
/// stderr; the merge refuses an incomplete set by name.
#[test]
fn the_default_sweep_sharded_four_ways_and_merged_is_the_whole_sweep_byte_for_byte() {
    let study = ["sweep"];
    let whole = tempfile::tempdir().unwrap();
    let mut args = study.to_vec();
    args.extend(["--out", whole.path().to_str().unwrap()]);
    let out = stabilizer(&args, Some("2"));
    assert!(out.status.success(), "{}", text(&out.stderr));

    let shards = tempfile::tempdir().unwrap();
    for i in 0..4 {
        let part = format!("{i}/4");
        let mut args = study.to_vec();
        args.extend(["--shard", &part, "--out", shards.path().to_str().unwrap()]);
        let out = stabilizer(&args, Some("1"));
        assert!(out.status.success(), "{}", text(&out.stderr));
        let err = text(&out.stderr);
        assert!(
            err.contains(&format!("sweep shard {part}: ")) && err.contains("(100 %)"),
            "progress on stderr: {err}"
        );
        assert!(shards.path().join(format!("shard-{i}-of-4.shard")).exists());
        if i == 2 {
            // Three of four: the merge says which one is missing.
            let merged = tempfile::tempdir().unwrap();
            let out = stabilizer(
                &[
                    "sweep",
                    "merge",
                    shards.path().to_str().unwrap(),
                    "--out",
                    merged.path().to_str().unwrap(),
                ],
                None,
            );
            assert!(!out.status.success());
            assert!(
                text(&out.stderr).contains("shard 3/4 is missing"),
                "{}",
                text(&out.stderr)
            );
        }
    }
    let merged = tempfile::tempdir().unwrap();
    let out = stabilizer(
        &[
            "sweep",
            "merge",
            shards.path().to_str().unwrap(),
            "--out",
            merged.path().to_str().unwrap(),
        ],
        None,
    );
    assert!(out.status.success(), "{}", text(&out.stderr));
    let mut names: Vec<String> = std::fs::read_dir(whole.path())
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    names.sort();
    assert!(names.len() >= 7, "CSVs and figures: {names:?}");
    for name in &names {
        let a = std::fs::read(whole.path().join(name)).unwrap();
        let b = std::fs::read(merged.path().join(name))
            .unwrap_or_else(|e| panic!("the merge wrote no {name}: {e}"));
        assert!(
            a == b,
            "{name} differs between the whole sweep and the merge"
        );
    }
    let rows = std::fs::read_to_string(merged.path().join("replications.csv")).unwrap();
    assert_eq!(rows.lines().count(), 1 + 28_800);
    let bad = stabilizer(&["sweep", "--shard", "4/4", "--reps", "1"], None);
    assert!(!bad.status.success());
    assert!(
        text(&bad.stderr).contains("0 <= I < N"),
        "{}",
        text(&bad.stderr)
    );
}
