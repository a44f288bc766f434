//! Starting the children: which program runs each role, and with which
//! arguments (one config file for all, a report file each, CPUs, record).

use std::io::{BufRead as _, Write as _};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::{Arc, Mutex};

use super::LaunchError;
use crate::placement::Placement;
use crate::transport::Role;

/// How to start one role.
#[derive(Debug, Clone)]
pub struct ChildSpec {
    pub role: Role,
    pub program: PathBuf,
    pub args: Vec<String>,
}

impl ChildSpec {
    /// Starts it (stdin and stdout closed); its log goes to our stderr line
    /// by line through an [`ErrorTap`], which keeps its first error line.
    pub fn spawn(&self) -> Result<(Child, ErrorTap), LaunchError> {
        let mut child = Command::new(&self.program)
            .args(&self.args)
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(Stdio::piped())
            .spawn()
            .map_err(|source| LaunchError::Spawn {
                name: self.program.display().to_string(),
                source,
            })?;
        let tap = match child.stderr.take() {
            Some(pipe) => ErrorTap::forward(pipe),
            None => ErrorTap::default(),
        };
        Ok((child, tap))
    }
}

/// A child's stderr, forwarded to ours whole line by line (the three
/// children's lines never interleave mid-line) by a thread that keeps the
/// first line that reports an error ([`is_error_line`]) for the run's
/// summary.
#[derive(Debug, Default)]
pub struct ErrorTap {
    first: Arc<Mutex<Option<String>>>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl ErrorTap {
    fn forward(pipe: std::process::ChildStderr) -> ErrorTap {
        let first = Arc::new(Mutex::new(None));
        let keep = Arc::clone(&first);
        let thread = std::thread::Builder::new()
            .name("stderr-tap".into())
            .spawn(move || {
                let mut reader = std::io::BufReader::new(pipe);
                let mut line = Vec::new();
                while reader.read_until(b'\n', &mut line).is_ok_and(|n| n > 0) {
                    if !line.ends_with(b"\n") {
                        line.push(b'\n');
                    }
                    let _ = std::io::stderr().lock().write_all(&line);
                    let text = String::from_utf8_lossy(&line).trim_end().to_string();
                    if is_error_line(&text) {
                        let mut slot = keep.lock().unwrap_or_else(|e| e.into_inner());
                        slot.get_or_insert(text);
                    }
                    line.clear();
                }
            })
            .ok();
        ErrorTap { first, thread }
    }

    /// Waits for the child's stderr to close (it has exited) and returns
    /// its first error line, if it printed one.
    pub fn finish(mut self) -> Option<String> {
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
        self.first.lock().unwrap_or_else(|e| e.into_inner()).take()
    }
}

/// A line that says why a process failed: the roles' `[ROLE] error: ...`,
/// a panic's `panicked at`, or a bare `error: ...` (clap's usage errors).
pub fn is_error_line(line: &str) -> bool {
    line.contains("] error: ") || line.starts_with("error: ") || line.contains("panicked at")
}

/// The program and leading arguments that start `role`: the dedicated
/// `stabilizer-ROLE` binary in `dir` when it exists, else the `stabilizer`
/// binary's `ROLE` subcommand (the same code; `cargo run` builds only that one).
pub fn role_command(dir: &Path, role: Role) -> Result<(PathBuf, Vec<String>), LaunchError> {
    let name = role.name();
    let dedicated = dir.join(format!("stabilizer-{name}"));
    if dedicated.is_file() {
        return Ok((dedicated, Vec::new()));
    }
    let main = dir.join("stabilizer");
    if main.is_file() {
        return Ok((main, vec![name.to_string()]));
    }
    Err(LaunchError::MissingBinary {
        name: format!("stabilizer-{name}"),
        dir: dir.to_path_buf(),
    })
}

/// Where the run's files are.
#[derive(Debug, Clone)]
pub struct RunFiles {
    pub dir: PathBuf,
    /// The merged config every child reads.
    pub config: PathBuf,
    /// The plant's per-step CSV, if one is written.
    pub record: Option<PathBuf>,
}

impl RunFiles {
    pub fn report(&self, role: Role) -> PathBuf {
        self.dir.join(format!("{}.json", role.name()))
    }

    pub fn checkpoint(&self) -> PathBuf {
        self.dir.join("estimator.state.json")
    }
}

/// The children of a run, in start order: the estimator and controller
/// first (they wait for the plant), then the built-in plant unless the
/// plant is external.
pub fn child_specs(
    bin_dir: &Path,
    files: &RunFiles,
    placement: &Placement,
    external_plant: bool,
    extra_subscribers: usize,
) -> Result<Vec<ChildSpec>, LaunchError> {
    let mut roles = vec![Role::Estimator, Role::Controller];
    if !external_plant {
        roles.push(Role::Plant);
    }
    roles
        .into_iter()
        .map(|role| {
            let (program, mut args) = role_command(bin_dir, role)?;
            args.extend([
                "--config".to_string(),
                files.config.display().to_string(),
                "--report".to_string(),
                files.report(role).display().to_string(),
            ]);
            let cpu = match role {
                Role::Plant => placement.plant,
                Role::Controller => placement.controller,
                Role::Estimator => placement.estimator,
            };
            if let Some(cpu) = cpu {
                args.extend(["--cpu".to_string(), cpu.to_string()]);
            }
            match role {
                Role::Estimator => {
                    args.extend([
                        "--state-file".to_string(),
                        files.checkpoint().display().to_string(),
                    ]);
                }
                Role::Plant => {
                    if let Some(r) = &files.record {
                        args.extend(["--record".to_string(), r.display().to_string()]);
                    }
                    if extra_subscribers > 0 {
                        // The controller, the estimator and the others
                        // (a monitor) before the first tick.
                        args.extend([
                            "--min-subscribers".to_string(),
                            (2 + extra_subscribers).to_string(),
                        ]);
                    }
                }
                Role::Controller => {}
            }
            Ok(ChildSpec {
                role,
                program,
                args,
            })
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn each_role_gets_its_report_cpu_and_files() {
        let dir = tempfile::tempdir().unwrap();
        std::fs::write(dir.path().join("stabilizer"), "").unwrap();
        let files = RunFiles {
            dir: PathBuf::from("/run/x"),
            config: PathBuf::from("/run/x/loop.toml"),
            record: Some(PathBuf::from("/run/x/record.csv")),
        };
        let placement = Placement {
            plant: Some(0),
            controller: Some(1),
            estimator: None,
            description: String::new(),
        };
        let specs = child_specs(dir.path(), &files, &placement, false, 0).unwrap();
        let roles: Vec<Role> = specs.iter().map(|s| s.role).collect();
        assert_eq!(roles, [Role::Estimator, Role::Controller, Role::Plant]);
        let plant = &specs[2];
        // No dedicated binary: the main binary's subcommand.
        assert_eq!(plant.args[0], "plant");
        let joined = plant.args.join(" ");
        assert!(joined.contains("--report /run/x/plant.json"), "{joined}");
        assert!(joined.contains("--cpu 0"), "{joined}");
        assert!(joined.contains("--record /run/x/record.csv"), "{joined}");
        let estimator = specs[0].args.join(" ");
        assert!(estimator.contains("--state-file /run/x/estimator.state.json"));
        assert!(!estimator.contains("--cpu"), "{estimator}");
        let external = child_specs(dir.path(), &files, &placement, true, 0).unwrap();
        assert_eq!(external.len(), 2, "no plant child for an external plant");
    }

    #[test]
    fn a_childs_first_error_line_is_kept_and_every_line_forwarded() {
        let spec = ChildSpec {
            role: Role::Plant,
            program: "/bin/sh".into(),
            args: vec![
                "-c".into(),
                "echo '[plant] waiting' >&2; echo '[plant] error: no room in /dev/shm' >&2; echo 'error: later' >&2; exit 1".into(),
            ],
        };
        let (mut child, tap) = spec.spawn().unwrap();
        assert_eq!(child.wait().unwrap().code(), Some(1));
        assert_eq!(
            tap.finish().as_deref(),
            Some("[plant] error: no room in /dev/shm")
        );
        assert!(is_error_line("thread 'main' panicked at src/x.rs:1:1:"));
        assert!(!is_error_line("[estimator] refused 3 errors of fit"));
    }

    #[test]
    fn a_missing_binary_says_how_to_build_it() {
        let dir = tempfile::tempdir().unwrap();
        let err = role_command(dir.path(), Role::Controller).unwrap_err();
        let msg = err.to_string();
        assert!(
            msg.contains("stabilizer-controller") && msg.contains("cargo build"),
            "{msg}"
        );
    }
}
