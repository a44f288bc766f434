//! No one else on the machine can tamper with a loop (issue 14), with real
//! processes: run directories that are not private are refused, no symbolic
//! link is followed when a checkpoint is written, a checkpoint someone else
//! could have written (or holding bad numbers) is refused by name and the
//! run starts over and still stabilizes, and every file a run leaves in its
//! run directory is 0600. Runs as root in CI (`chown` to uid 65534).

use std::os::unix::fs::{MetadataExt, PermissionsExt};
use std::path::Path;
use std::process::{Command, Output, Stdio};
use std::sync::Mutex;
use std::time::Duration;

use serde_json::Value;

/// One live loop at a time from this file (a 2-core machine).
static LIVE: Mutex<()> = Mutex::new(());

const NOBODY: u32 = 65534;

fn is_root() -> bool {
    // SAFETY: geteuid has no preconditions.
    unsafe { libc::geteuid() == 0 }
}

mod support;
use support::hand_loop::{Loop, wait_ok};

fn mode(path: &Path) -> u32 {
    std::fs::symlink_metadata(path).unwrap().mode() & 0o7777
}

/// `stabilizer run` of a short loop; `env` are extra environment variables
/// (`None`: removed).
fn stabilizer_run(args: &[&str], env: &[(&str, Option<&Path>)]) -> Output {
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_stabilizer"));
    cmd.args([
        "run",
        "--json",
        "--exploration",
        "paper",
        "--rate-hz",
        "200",
        "--settle-steps",
        "400",
        "--timeout",
        "60",
    ])
    .args(args);
    for (k, v) in env {
        match v {
            Some(v) => cmd.env(k, v),
            None => cmd.env_remove(k),
        };
    }
    cmd.stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .output()
        .unwrap()
}

fn assert_refused(out: &Output, needle: &str) {
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "refused: {stderr}");
    assert!(out.stdout.is_empty(), "no run: {stderr}");
    assert!(stderr.contains(needle), "`{needle}` in: {stderr}");
}

#[test]
fn run_directories_of_another_user_or_open_to_others_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    let loop_name = format!("s{}-dir", std::process::id());
    // A run directory someone left world-writable.
    let open = dir.path().join("open");
    std::fs::create_dir(&open).unwrap();
    std::fs::set_permissions(&open, std::fs::Permissions::from_mode(0o777)).unwrap();
    let out = stabilizer_run(
        &["--loop", &loop_name, "--run-dir", open.to_str().unwrap()],
        &[],
    );
    assert_refused(&out, "has mode 0777");
    assert!(!open.join("loop.toml").exists(), "nothing written into it");
    // The private base directory under $TMPDIR, made world-writable.
    let tmp = dir.path().join("tmp");
    std::fs::create_dir(&tmp).unwrap();
    // SAFETY: geteuid has no preconditions.
    let base = tmp.join(format!("stabilizer-{}", unsafe { libc::geteuid() }));
    std::fs::create_dir(&base).unwrap();
    std::fs::set_permissions(&base, std::fs::Permissions::from_mode(0o777)).unwrap();
    let env = [("TMPDIR", Some(tmp.as_path())), ("XDG_RUNTIME_DIR", None)];
    let out = stabilizer_run(&["--loop", &loop_name], &env);
    assert_refused(&out, "has mode 0777");
    // An $XDG_RUNTIME_DIR open to others.
    let out = stabilizer_run(&["--loop", &loop_name], &[("XDG_RUNTIME_DIR", Some(&open))]);
    assert_refused(&out, "has mode 0777");
    assert!(!open.join("stabilizer").exists());
    if !is_root() {
        eprintln!("not root: the chown cases need root (CI runs them)");
        return;
    }
    // A run directory another user created first, private to them.
    let theirs = dir.path().join("theirs");
    std::fs::create_dir(&theirs).unwrap();
    std::fs::set_permissions(&theirs, std::fs::Permissions::from_mode(0o700)).unwrap();
    std::os::unix::fs::chown(&theirs, Some(NOBODY), Some(NOBODY)).unwrap();
    let out = stabilizer_run(
        &["--loop", &loop_name, "--run-dir", theirs.to_str().unwrap()],
        &[],
    );
    assert_refused(&out, "is owned by uid 65534");
    assert!(!theirs.join("loop.toml").exists());
    // The same at the default location: the predictable base directory.
    std::fs::set_permissions(&base, std::fs::Permissions::from_mode(0o700)).unwrap();
    std::os::unix::fs::chown(&base, Some(NOBODY), Some(NOBODY)).unwrap();
    let out = stabilizer_run(&["--loop", &loop_name], &env);
    assert_refused(&out, "is owned by uid 65534");
    assert_eq!(std::fs::read_dir(&base).unwrap().count(), 0);
}

/// A fresh run that learned on its own: finished, stabilizing, nothing resumed.
fn assert_started_over(e: &Value) {
    assert_eq!(e["outcome"], "finished", "{e}");
    assert_eq!(e["resumed_from_checkpoint"], false, "{e}");
    assert_eq!(e["resumed_rows"], 0, "{e}");
    assert!(e["estimated_rho"].as_f64().unwrap() < 1.0, "{e}");
}

#[test]
fn a_link_at_the_checkpoint_temp_name_is_not_followed() {
    let _live = LIVE.lock().unwrap_or_else(|e| e.into_inner());
    let l = Loop::new("s", "link");
    let victim = l.dir.path().join("victim.txt");
    std::fs::write(&victim, "precious").unwrap();
    let mut est = l.start("estimator", 0);
    // The estimator writes its first checkpoint after the plant's first
    // state: plant the link at its temp name before the plant starts.
    let tmp = l
        .dir
        .path()
        .join(format!(".estimator.state.json.{}.tmp", est.id()));
    std::os::unix::fs::symlink(&victim, &tmp).unwrap();
    let e = l.finish(&mut est, 0);
    assert_eq!(e["outcome"], "finished", "{e}");
    assert!(e["checkpoints_written"].as_u64().unwrap() >= 3, "{e}");
    assert_eq!(std::fs::read_to_string(&victim).unwrap(), "precious");
    assert!(
        std::fs::symlink_metadata(&tmp).is_err(),
        "the link was removed, not followed"
    );
}

/// `ck` with a fresh `written_ns` (so age is never the reason), edited.
fn tampered(ck: &Value, edit: impl FnOnce(&mut Value)) -> String {
    let mut v = ck.clone();
    let now = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .unwrap()
        .as_nanos() as u64;
    v["written_ns"] = now.into();
    edit(&mut v);
    v.to_string()
}

/// Writes `text` at `path` as a regular 0600 file of this user, then `mode`.
fn plant_checkpoint(path: &Path, text: &str, mode: u32) {
    let _ = std::fs::remove_file(path);
    std::fs::write(path, text).unwrap();
    std::fs::set_permissions(path, std::fs::Permissions::from_mode(mode)).unwrap();
}

#[test]
fn tampered_checkpoints_are_refused_by_name_and_the_run_starts_over() {
    let _live = LIVE.lock().unwrap_or_else(|e| e.into_inner());
    let l = Loop::new("s", "ck");
    // A real checkpoint: the one the estimator holds in mid-exploration.
    let mut est = l.start("estimator", 0);
    let mut ctl = l.start("controller", 0);
    let mut plant = l.start("plant", 0);
    std::thread::sleep(Duration::from_millis(600));
    let text = std::fs::read_to_string(l.state_file()).expect("a checkpoint in mid-exploration");
    assert_eq!(mode(&l.state_file()), 0o600, "checkpoints are written 0600");
    wait_ok(&mut plant, "plant");
    wait_ok(&mut ctl, "controller");
    wait_ok(&mut est, "estimator");
    let ck: Value = serde_json::from_str(&text).unwrap();
    assert_eq!(
        ck["format_version"],
        stabilizer::roles::checkpoint::FORMAT_VERSION,
        "this build writes its own checkpoint format"
    );
    let rows: u64 = ck["core"]["learner"]["episodes"]
        .as_array()
        .unwrap()
        .iter()
        .map(|e| e["ls"]["rows"].as_u64().unwrap())
        .sum::<u64>();
    assert!(rows > 20, "the checkpoint holds fitted rows: {rows}");

    // Control: the same checkpoint, untouched, is resumed.
    plant_checkpoint(&l.state_file(), &tampered(&ck, |_| {}), 0o600);
    let e = l.run(1);
    assert_eq!(e["resumed_from_checkpoint"], true, "{e}");
    assert!(e["resumed_rows"].as_u64().unwrap() > 20, "{e}");
    assert_eq!(e["outcome"], "finished", "{e}");

    let p = ck["run"]["p"].as_u64().unwrap();
    let mut cases: Vec<(&str, String, u32, &str)> = vec![
        (
            "group-writable",
            tampered(&ck, |_| {}),
            0o620,
            "has mode 0620: group or others can write to it",
        ),
        (
            "world-writable",
            tampered(&ck, |_| {}),
            0o602,
            "has mode 0602: group or others can write to it",
        ),
        (
            "a NaN",
            tampered(&ck, |v| v["core"]["last"]["x"][0] = "@NAN@".into())
                .replace("\"@NAN@\"", "NaN"),
            0o600,
            "holds a number that is not finite (NaN or infinity) in `NaN`",
        ),
        (
            "a wrong dimension",
            tampered(&ck, |v| {
                v["core"]["last"]["x"]
                    .as_array_mut()
                    .unwrap()
                    .push(0.5.into())
            }),
            0o600,
            "is inconsistent: the last state has",
        ),
    ];
    let wrong_dim = format!("entries, expected p = {p}");
    if is_root() {
        cases.push((
            "another owner",
            tampered(&ck, |_| {}),
            0o600,
            "is owned by uid 65534, not by this user",
        ));
    } else {
        eprintln!("not root: the chown case needs root (CI runs it)");
    }
    for (i, (what, text, file_mode, reason)) in cases.into_iter().enumerate() {
        plant_checkpoint(&l.state_file(), &text, file_mode);
        if what == "another owner" {
            std::os::unix::fs::chown(l.state_file(), Some(NOBODY), Some(NOBODY)).unwrap();
        }
        let e = l.run(2 + i);
        let refused = e["checkpoint_refused"]
            .as_str()
            .unwrap_or_else(|| panic!("{what}: {e}"));
        assert!(refused.contains(reason), "{what}: `{reason}` in {refused}");
        assert!(
            refused.contains("delete it"),
            "{what}: says what to do: {refused}"
        );
        if what == "a wrong dimension" {
            assert!(refused.contains(&wrong_dim), "{refused}");
        }
        assert_started_over(&e);
        // The finished run removed the file it did not trust.
        assert!(!l.state_file().exists(), "{what}");
    }
}

#[test]
fn every_file_a_run_leaves_in_its_run_directory_is_0600() {
    let _live = LIVE.lock().unwrap_or_else(|e| e.into_inner());
    let dir = tempfile::tempdir().unwrap();
    let run_dir = dir.path().join("run");
    let plot = dir.path().join("run.png");
    let loop_name = format!("s{}-modes", std::process::id());
    let out = stabilizer_run(
        &[
            "--loop",
            &loop_name,
            "--run-dir",
            run_dir.to_str().unwrap(),
            // The record goes into the run directory, for the plot.
            "--plot",
            plot.to_str().unwrap(),
        ],
        &[],
    );
    let stderr = String::from_utf8_lossy(&out.stderr);
    let v: Value = serde_json::from_slice(&out.stdout).unwrap_or_else(|e| panic!("{e}: {stderr}"));
    assert_eq!(v["outcome"], "finished", "{stderr}");
    assert_eq!(v["stabilized"], true, "{stderr}");
    assert_eq!(mode(&run_dir), 0o700);
    let mut names: Vec<String> = Vec::new();
    for entry in std::fs::read_dir(&run_dir).unwrap() {
        let entry = entry.unwrap();
        let name = entry.file_name().to_string_lossy().into_owned();
        let meta = std::fs::symlink_metadata(entry.path()).unwrap();
        assert!(meta.is_file(), "{name} is a regular file");
        assert_eq!(meta.mode() & 0o7777, 0o600, "{name}");
        names.push(name);
    }
    names.sort();
    assert_eq!(
        names,
        [
            "controller.json",
            "estimator.json",
            "loop.toml",
            "plant.json",
            "record.csv"
        ],
        "and no temp files are left"
    );
}
