//! The main job as normal users: real loops started with `setpriv` as
//! unprivileged accounts (no CAP_SYS_NICE, no CAP_IPC_LOCK, the default
//! 8 MiB memlock limit) on a machine where root has already run loops and
//! iceoryx2's shared default directory `/tmp/iceoryx2` exists with root's
//! mode 0750 (what made every other user's run fail).
//!
//! These tests need root (to become the users) and the accounts named in
//! `STABILIZER_TEST_USERS` (comma separated; `scripts/test.sh` creates
//! two). Run as a normal user, the whole suite is already unprivileged and
//! these are skipped; `STABILIZER_REQUIRE_UNPRIVILEGED=1` (set by
//! `scripts/test.sh` as root) makes a missing account a failure.

use std::os::unix::fs::{MetadataExt, PermissionsExt};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output, Stdio};
use std::time::Duration;

use serde_json::Value;

/// The test accounts, or `None` (skipped) when this is not root or none
/// are configured.
fn users() -> Option<Vec<String>> {
    // SAFETY: geteuid has no preconditions.
    let root = unsafe { libc::geteuid() } == 0;
    let names: Vec<String> = std::env::var("STABILIZER_TEST_USERS")
        .unwrap_or_default()
        .split(',')
        .filter(|s| !s.is_empty())
        .map(str::to_string)
        .collect();
    if root && names.len() >= 2 {
        return Some(names);
    }
    assert!(
        !required(),
        "STABILIZER_REQUIRE_UNPRIVILEGED=1 but this is {} with STABILIZER_TEST_USERS={names:?}: run `bash scripts/test.sh` as root (it creates two accounts)",
        if root { "root" } else { "not root" }
    );
    eprintln!(
        "skipped: needs root and two accounts in STABILIZER_TEST_USERS (scripts/test.sh sets them up)"
    );
    None
}

/// `STABILIZER_REQUIRE_UNPRIVILEGED=1`: a missing account or venv fails.
fn required() -> bool {
    std::env::var("STABILIZER_REQUIRE_UNPRIVILEGED").as_deref() == Ok("1")
}

/// A directory every user can read, holding copies of the release
/// binaries (the build tree may be under a home only root can enter).
struct Stage {
    dir: tempfile::TempDir,
}

impl Stage {
    fn new() -> Stage {
        let dir = tempfile::Builder::new()
            .prefix("stabilizer-unpriv-")
            .tempdir_in("/tmp")
            .unwrap();
        std::fs::set_permissions(dir.path(), std::fs::Permissions::from_mode(0o755)).unwrap();
        let bin = Path::new(env!("CARGO_BIN_EXE_stabilizer"));
        let from = bin.parent().unwrap();
        for name in [
            "stabilizer",
            "stabilizer-plant",
            "stabilizer-controller",
            "stabilizer-estimator",
        ] {
            let src = from.join(name);
            if src.is_file() {
                let dst = dir.path().join(name);
                std::fs::copy(&src, &dst).unwrap();
                std::fs::set_permissions(&dst, std::fs::Permissions::from_mode(0o755)).unwrap();
            }
        }
        // The Rust example plant (built by `cargo test`, on plant_api).
        let example = from.join("examples").join("minimal_plant");
        if example.is_file() {
            let dst = dir.path().join("minimal_plant");
            std::fs::copy(&example, &dst).unwrap();
            std::fs::set_permissions(&dst, std::fs::Permissions::from_mode(0o755)).unwrap();
        }
        let plant = Path::new(env!("CARGO_MANIFEST_DIR")).join("examples/minimal_plant.py");
        let dst = dir.path().join("minimal_plant.py");
        std::fs::copy(plant, &dst).unwrap();
        std::fs::set_permissions(&dst, std::fs::Permissions::from_mode(0o644)).unwrap();
        Stage { dir }
    }

    fn bin(&self) -> PathBuf {
        self.dir.path().join("stabilizer")
    }
}

/// `program args` as `user` (real and effective ids, the user's groups, no
/// capabilities), with a login-like environment of its own: no
/// XDG_RUNTIME_DIR, TMPDIR or anything of root's.
fn as_user(user: &str, program: &Path, args: &[&str]) -> Command {
    let mut c = Command::new("setpriv");
    c.args([
        "--reuid",
        user,
        "--regid",
        user,
        "--init-groups",
        "--reset-env",
        "--",
    ])
    .arg(program)
    .args(args)
    .current_dir("/tmp")
    .env_clear()
    .env("PATH", "/usr/local/bin:/usr/bin:/bin")
    .env("LANG", "C.UTF-8");
    c
}

fn uid_of(user: &str) -> u32 {
    let out = Command::new("id").args(["-u", user]).output().unwrap();
    String::from_utf8_lossy(&out.stdout).trim().parse().unwrap()
}

fn json_of(out: &Output, who: &str) -> Value {
    let stderr = String::from_utf8_lossy(&out.stderr);
    serde_json::from_slice(&out.stdout).unwrap_or_else(|e| {
        panic!(
            "{who}: stdout is not one JSON object ({e}), exit {:?}; stderr:\n{stderr}",
            out.status
        )
    })
}

fn assert_stabilized(v: &Value, who: &str, stderr: &str) {
    assert_eq!(v["outcome"], "finished", "{who}: {stderr}");
    assert_eq!(v["stabilized"], true, "{who}: {stderr}");
    assert!(
        v["errors"]["plant"].is_null()
            && v["errors"]["controller"].is_null()
            && v["errors"]["estimator"].is_null(),
        "{who}: {}",
        v["errors"]
    );
}

/// iceoryx2's stock default directory as root's processes of another
/// program leave it (mode 0750): what broke every other user's run.
fn leave_roots_default_iceoryx2_dir() {
    for d in [
        "/tmp/iceoryx2",
        "/tmp/iceoryx2/nodes",
        "/tmp/iceoryx2/services",
    ] {
        let _ = std::fs::create_dir(d);
        let _ = std::fs::set_permissions(d, std::fs::Permissions::from_mode(0o750));
    }
}

/// A user's loop files: its iceoryx2 directory is its own with mode 0700,
/// and every file of its prefix in /dev/shm is its own, none open to others.
fn assert_private_space(user: &str) {
    let uid = uid_of(user);
    let root = PathBuf::from(format!("/tmp/stabilizer-{uid}/iceoryx2"));
    let meta = std::fs::symlink_metadata(&root).unwrap();
    assert!(meta.is_dir(), "{}", root.display());
    assert_eq!(meta.uid(), uid, "{} owner", root.display());
    assert_eq!(meta.mode() & 0o777, 0o700, "{} mode", root.display());
    let prefix = format!("iox2.u{uid}_");
    let mut seen = 0;
    for e in std::fs::read_dir("/dev/shm").unwrap().flatten() {
        let name = e.file_name().to_string_lossy().into_owned();
        if !name.starts_with(&prefix) {
            continue;
        }
        seen += 1;
        let m = e.metadata().unwrap();
        assert_eq!(m.uid(), uid, "/dev/shm/{name} owner");
        assert_eq!(m.mode() & 0o077, 0, "/dev/shm/{name} mode {:o}", m.mode());
    }
    assert!(seen > 0, "no /dev/shm file of {user}'s prefix {prefix}");
}

/// The README's main command, as a normal user, after root ran one: it
/// finishes stabilized with the defaults, and the report says what
/// `--rt` could and could not do without privileges.
#[test]
fn a_normal_user_runs_the_default_loop_after_root_ran_one() {
    let Some(users) = users() else { return };
    let stage = Stage::new();
    leave_roots_default_iceoryx2_dir();
    let root_run = Command::new(stage.bin())
        .args(["run", "--json"])
        .output()
        .unwrap();
    assert_stabilized(
        &json_of(&root_run, "root"),
        "root",
        &String::from_utf8_lossy(&root_run.stderr),
    );
    let out = as_user(&users[0], &stage.bin(), &["run", "--json"])
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr).into_owned();
    let v = json_of(&out, &users[0]);
    assert_stabilized(&v, &users[0], &stderr);
    for role in ["plant", "controller"] {
        let rt = &v[role]["rt"];
        let refused = rt["refused"].to_string();
        assert!(
            refused.contains("SCHED_FIFO") && refused.contains("CAP_SYS_NICE"),
            "{role}: {rt}"
        );
        // The memory lock is either taken whole or skipped with the numbers.
        let applied = rt["applied"].to_string();
        assert!(
            applied.contains("mlockall(MCL_CURRENT)") || refused.contains("memory lock skipped"),
            "{role}: {rt}"
        );
        assert!(!applied.contains("MCL_FUTURE"), "{role}: {rt}");
    }
    assert_private_space(&users[0]);
}

fn spawn_json(mut c: Command) -> Child {
    c.stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap()
}

/// Two users and root run loops of the same name at the same time: each
/// loop finishes stabilized in its own space and none sees another's.
#[test]
fn two_users_and_root_run_loops_of_the_same_name_at_once() {
    let Some(users) = users() else { return };
    let stage = Stage::new();
    let args = ["run", "--json", "--loop", "shared-name", "--wait", "event"];
    let mut runs: Vec<(String, Child)> = users
        .iter()
        .take(2)
        .map(|u| (u.clone(), spawn_json(as_user(u, &stage.bin(), &args))))
        .collect();
    let mut root = Command::new(stage.bin());
    root.args(args);
    runs.push(("root".into(), spawn_json(root)));
    for (who, child) in runs {
        let out = child.wait_with_output().unwrap();
        let stderr = String::from_utf8_lossy(&out.stderr).into_owned();
        let v = json_of(&out, &who);
        assert_stabilized(&v, &who, &stderr);
        // One plant per loop: each estimator saw exactly its own plant.
        assert_eq!(v["estimator"]["plant_restarts"], 0, "{who}: {stderr}");
    }
    for u in users.iter().take(2) {
        assert_private_space(u);
    }
}

/// `stabilizer run --plant external` on loop `name` as `user` (event
/// waits: robust on a loaded 2-vCPU machine), in the background.
fn external_service(user: &str, stage: &Stage, name: &str, extra: &[&str]) -> Child {
    let mut args = vec![
        "run",
        "--plant",
        "external",
        "--json",
        "--loop",
        name,
        "--wait",
        "event",
        "--connect-timeout",
        "30",
    ];
    args.extend_from_slice(extra);
    spawn_json(as_user(user, &stage.bin(), &args))
}

/// The Python interpreter of the test account's own venv (made by
/// `scripts/test.sh` with the plant package), if any.
fn user_python() -> Option<PathBuf> {
    let p = PathBuf::from(std::env::var_os("STABILIZER_TEST_USER_PYTHON")?);
    p.is_file().then_some(p)
}

/// An external Python plant of a normal user, killed with SIGKILL in the
/// middle of the run and started again: the user's service cleans up the
/// dead node in the user's own space and stabilizes the restarted plant.
#[test]
fn a_normal_users_python_plant_restarted_after_sigkill_is_stabilized() {
    let Some(users) = users() else { return };
    let Some(python) = user_python() else {
        assert!(
            !required(),
            "STABILIZER_TEST_USER_PYTHON is not set to the test account's venv python (scripts/test.sh makes it)"
        );
        eprintln!("skipped: no Python venv for the test account");
        return;
    };
    let user = &users[1];
    let stage = Stage::new();
    let service = external_service(user, &stage, "pyuser", &["--settle-steps", "1500"]);
    let script = stage.dir.path().join("minimal_plant.py");
    let script = script.to_str().unwrap();
    // The first plant: killed with SIGKILL while the service learns.
    let mut first = as_user(user, &python, &[script, "pyuser"])
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    std::thread::sleep(Duration::from_millis(1500));
    assert!(
        first.try_wait().unwrap().is_none(),
        "the first Python plant ended early"
    );
    // SAFETY: SIGKILL to our own child (setpriv execs the plant in place).
    unsafe { libc::kill(first.id() as libc::pid_t, libc::SIGKILL) };
    let _ = first.wait();
    std::thread::sleep(Duration::from_millis(300));
    let second = as_user(user, &python, &[script, "pyuser"])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let plant_out = second.wait_with_output().unwrap();
    assert!(
        plant_out.status.success(),
        "restarted plant: {}",
        String::from_utf8_lossy(&plant_out.stderr)
    );
    let out = service.wait_with_output().unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr).into_owned();
    let v = json_of(&out, user);
    assert_stabilized(&v, user, &stderr);
    assert_eq!(v["estimator"]["plant_restarts"], 1, "{stderr}");
    assert_private_space(user);
}

/// The Rust example plant (on `stabilizer::plant_api`) of a normal user
/// against that user's service: stabilized, in the user's own space.
#[test]
fn a_normal_users_rust_example_plant_is_stabilized() {
    let Some(users) = users() else { return };
    let stage = Stage::new();
    let plant = stage.dir.path().join("minimal_plant");
    assert!(
        plant.is_file(),
        "target/release/examples/minimal_plant is built by `cargo test`"
    );
    let user = &users[0];
    let service = external_service(user, &stage, "rsuser", &[]);
    let out = as_user(user, &plant, &["rsuser"]).output().unwrap();
    assert!(
        out.status.success(),
        "the Rust example plant: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let out = service.wait_with_output().unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr).into_owned();
    assert_stabilized(&json_of(&out, user), user, &stderr);
    assert_private_space(user);
}
