//! The loop's files on disk, kept private to the user who runs it.
//!
//! * [`private_dir`]: where run directories and default checkpoints live:
//!   `$XDG_RUNTIME_DIR/stabilizer` when `XDG_RUNTIME_DIR` is set, else
//!   `$TMPDIR/stabilizer-UID`. Created with mode 0700; an existing one is
//!   used only if [`ensure_private_dir`] accepts it.
//! * [`ensure_private_dir`]: creates a directory with mode 0700, or accepts
//!   an existing one only when it is a real directory (not a symbolic link)
//!   owned by this user and not writable by group or others. Anyone else who
//!   could write to it could swap the files the loop reads back (its
//!   configuration, a checkpoint).
//! * [`write_private`] and [`create_private`]: every file the loop writes is
//!   created exclusively (`O_CREAT | O_EXCL | O_NOFOLLOW`) with mode 0600
//!   under the temporary name [`temp_path_for`] in the same directory, then
//!   renamed into place. A symbolic link planted at the temporary name is
//!   never followed (it is removed and the file created again), and one at
//!   the final name is replaced by the rename, not written through.

use std::fs::{File, OpenOptions};
use std::io::Write as _;
use std::os::unix::fs::{DirBuilderExt, MetadataExt, OpenOptionsExt, PermissionsExt};
use std::path::{Path, PathBuf};

/// Why a private directory cannot be used.
#[derive(Debug, thiserror::Error)]
pub enum PrivateDirError {
    #[error(
        "cannot create the directory {path}: {source}; check that its parent is writable, or choose another directory"
    )]
    Create {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("cannot inspect {path}: {source}; check its permissions or choose another directory")]
    Inspect {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{path} exists and is {kind}, not a directory; remove it or choose another directory")]
    NotADirectory { path: PathBuf, kind: &'static str },
    #[error(
        "the directory {path} is owned by uid {owner}, not by this user (uid {me}): whoever owns it could change the loop's configuration and checkpoints; remove it (or chown it to uid {me}) or choose another directory"
    )]
    Owner { path: PathBuf, owner: u32, me: u32 },
    #[error(
        "the directory {path} has mode {mode:04o}: group or others can write to it and could swap the loop's configuration and checkpoints; `chmod 700` it (or remove it) or choose another directory"
    )]
    Writable { path: PathBuf, mode: u32 },
}

/// The effective user id of this process.
pub fn current_uid() -> u32 {
    // SAFETY: geteuid has no preconditions and cannot fail.
    unsafe { libc::geteuid() }
}

/// The private directory of this user for run directories and default
/// checkpoints (see the module docs); created if missing.
pub fn private_dir() -> Result<PathBuf, PrivateDirError> {
    let dir = match std::env::var_os("XDG_RUNTIME_DIR")
        .map(PathBuf::from)
        .filter(|d| d.is_absolute())
    {
        Some(runtime) => {
            // The runtime directory itself must be this user's too.
            verify_private_dir(&runtime)?;
            runtime.join("stabilizer")
        }
        None => std::env::temp_dir().join(format!("stabilizer-{}", current_uid())),
    };
    ensure_private_dir(&dir)?;
    Ok(dir)
}

/// Creates `path` (and missing parents) with mode 0700, or accepts an
/// existing directory that [`verify_private_dir`] accepts.
pub fn ensure_private_dir(path: &Path) -> Result<(), PrivateDirError> {
    let create = || std::fs::DirBuilder::new().mode(0o700).create(path);
    let created = match create() {
        Ok(()) => Ok(()),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
            // The parents are the caller's choice: made with the usual mode.
            if let Some(parent) = path.parent() {
                std::fs::create_dir_all(parent).map_err(|source| PrivateDirError::Create {
                    path: parent.to_path_buf(),
                    source,
                })?;
            }
            create()
        }
        Err(e) => Err(e),
    };
    match created {
        Ok(()) => {}
        Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => {}
        Err(source) => {
            return Err(PrivateDirError::Create {
                path: path.to_path_buf(),
                source,
            });
        }
    }
    verify_private_dir(path)
}

/// Accepts `path` only if it is a directory (not a symbolic link to one),
/// owned by this user and not writable by group or others.
pub fn verify_private_dir(path: &Path) -> Result<(), PrivateDirError> {
    let meta = std::fs::symlink_metadata(path).map_err(|source| PrivateDirError::Inspect {
        path: path.to_path_buf(),
        source,
    })?;
    let ft = meta.file_type();
    if !ft.is_dir() {
        return Err(PrivateDirError::NotADirectory {
            path: path.to_path_buf(),
            kind: if ft.is_symlink() {
                "a symbolic link"
            } else if ft.is_file() {
                "a file"
            } else {
                "a special file"
            },
        });
    }
    let me = current_uid();
    if meta.uid() != me {
        return Err(PrivateDirError::Owner {
            path: path.to_path_buf(),
            owner: meta.uid(),
            me,
        });
    }
    let mode = meta.mode() & 0o7777;
    if mode & 0o022 != 0 {
        return Err(PrivateDirError::Writable {
            path: path.to_path_buf(),
            mode,
        });
    }
    Ok(())
}

/// The temporary name a file is written under before it is renamed to
/// `path`: `.NAME.PID.tmp` in the same directory (one writer per path per
/// process).
pub fn temp_path_for(path: &Path) -> PathBuf {
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    path.with_file_name(format!(".{name}.{}.tmp", std::process::id()))
}

/// Creates `tmp` exclusively with mode 0600, never through a symbolic link.
/// Something already at `tmp` (a leftover of a dead process with the same
/// pid, or a planted link) is unlinked, not followed, and creation retried once.
fn create_exclusive(tmp: &Path) -> std::io::Result<File> {
    let open = || {
        OpenOptions::new()
            .write(true)
            .create_new(true)
            .mode(0o600)
            .custom_flags(libc::O_NOFOLLOW | libc::O_CLOEXEC)
            .open(tmp)
    };
    let file = match open() {
        Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => {
            std::fs::remove_file(tmp)?;
            open()?
        }
        other => other?,
    };
    // Exactly 0600 whatever the umask.
    file.set_permissions(std::fs::Permissions::from_mode(0o600))?;
    Ok(file)
}

/// Writes `bytes` to `path` atomically and privately: a fresh 0600 file
/// at [`temp_path_for`], renamed over `path` (a reader never sees half a file).
pub fn write_private(path: &Path, bytes: &[u8]) -> std::io::Result<()> {
    let tmp = temp_path_for(path);
    let result = create_exclusive(&tmp).and_then(|mut f| {
        f.write_all(bytes)?;
        drop(f);
        std::fs::rename(&tmp, path)
    });
    if result.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    result
}

/// A fresh, empty 0600 file at `path` for streaming (the `--record` CSV):
/// created at [`temp_path_for`] and renamed into place at once, so the
/// file is visible under its name while it is written.
pub fn create_private(path: &Path) -> std::io::Result<File> {
    let tmp = temp_path_for(path);
    let file = create_exclusive(&tmp)?;
    if let Err(e) = std::fs::rename(&tmp, path) {
        let _ = std::fs::remove_file(&tmp);
        return Err(e);
    }
    Ok(file)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn mode(path: &Path) -> u32 {
        std::fs::symlink_metadata(path).unwrap().mode() & 0o7777
    }

    #[test]
    fn files_are_written_0600_and_a_link_at_the_temp_name_is_not_followed() {
        let dir = tempfile::tempdir().unwrap();
        let victim = dir.path().join("victim");
        std::fs::write(&victim, "precious").unwrap();
        let path = dir.path().join("out.json");
        std::os::unix::fs::symlink(&victim, temp_path_for(&path)).unwrap();
        write_private(&path, b"new").unwrap();
        assert_eq!(std::fs::read_to_string(&victim).unwrap(), "precious");
        assert_eq!(std::fs::read_to_string(&path).unwrap(), "new");
        assert_eq!(mode(&path), 0o600);
        assert!(!temp_path_for(&path).exists());
        // A link at the final name is replaced, not written through.
        let linked = dir.path().join("linked.json");
        std::os::unix::fs::symlink(&victim, &linked).unwrap();
        write_private(&linked, b"mine").unwrap();
        assert_eq!(std::fs::read_to_string(&victim).unwrap(), "precious");
        assert!(std::fs::symlink_metadata(&linked).unwrap().is_file());
        // Streaming files too.
        let rec = dir.path().join("record.csv");
        std::os::unix::fs::symlink(&victim, temp_path_for(&rec)).unwrap();
        let mut f = create_private(&rec).unwrap();
        f.write_all(b"a,b\n").unwrap();
        drop(f);
        assert_eq!(std::fs::read_to_string(&rec).unwrap(), "a,b\n");
        assert_eq!(mode(&rec), 0o600);
        assert_eq!(std::fs::read_to_string(&victim).unwrap(), "precious");
    }

    #[test]
    fn private_dirs_are_created_0700_and_unsafe_ones_refused() {
        let dir = tempfile::tempdir().unwrap();
        let fresh = dir.path().join("a").join("b");
        ensure_private_dir(&fresh).unwrap();
        assert_eq!(mode(&fresh), 0o700);
        // Reusing one's own private directory is fine.
        ensure_private_dir(&fresh).unwrap();
        let open = dir.path().join("open");
        std::fs::create_dir(&open).unwrap();
        std::fs::set_permissions(&open, std::fs::Permissions::from_mode(0o777)).unwrap();
        let e = ensure_private_dir(&open).unwrap_err();
        assert!(
            matches!(e, PrivateDirError::Writable { mode: 0o777, .. }),
            "{e}"
        );
        let link = dir.path().join("link");
        std::os::unix::fs::symlink(&fresh, &link).unwrap();
        let e = ensure_private_dir(&link).unwrap_err();
        assert!(matches!(e, PrivateDirError::NotADirectory { .. }), "{e}");
    }
}
