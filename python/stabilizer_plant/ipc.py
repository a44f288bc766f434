"""Where a loop's iceoryx2 files live: the same place as the Rust processes.

Every process of a loop must use the same iceoryx2 configuration, and
stabilizer's is per user (docs/PROTOCOL.md, "Domains and users"):

- **root path** ``<private>/iceoryx2/``, where ``<private>`` is
  ``$XDG_RUNTIME_DIR/stabilizer`` when ``XDG_RUNTIME_DIR`` is set (an
  absolute directory of this user, not writable by group or others), else
  ``$TMPDIR/stabilizer-UID`` (``/tmp`` without ``TMPDIR``); created with
  mode 0700;
- **prefix** ``NAME.uUID_`` for domain ``NAME``, ``iox2.uUID_`` for the
  default domain: ``/dev/shm`` is shared by all users, so the user id is in
  every file name there.

:func:`config` returns an iceoryx2 ``Config`` with both set, for the
package's own plant loop and for anyone who talks iceoryx2 directly.
"""

from __future__ import annotations

import os
import stat
from typing import Any, Optional

import iceoryx2 as iox2

#: Where iceoryx2 keeps the shared memory of every user.
SHM_DIR = "/dev/shm"


class IpcError(RuntimeError):
    """The loop's iceoryx2 directory or domain cannot be used; the message says why."""


def validate_domain(name: str) -> None:
    """1 to 32 characters from ``A-Z a-z 0-9 -``, and not ``iox2``."""
    ok = all(c.isascii() and (c.isalnum() or c == "-") for c in name)
    if not name or len(name) > 32 or not ok:
        raise IpcError(f"`{name}` is not a valid domain name: use 1 to 32 characters from A-Z a-z 0-9 -")
    if name == "iox2":
        raise IpcError("`iox2` names the default domain (prefix `iox2.uUID_`); pass domain=None to use it")


def prefix(domain: Optional[str] = None, uid: Optional[int] = None) -> str:
    """iceoryx2's ``global.prefix`` of ``domain`` for user ``uid`` (default: this user)."""
    if domain is not None:
        validate_domain(domain)
    return f"{domain or 'iox2'}.u{os.geteuid() if uid is None else uid}_"


def _verify_private_dir(path: str) -> None:
    try:
        st = os.lstat(path)
    except OSError as e:
        raise IpcError(f"cannot inspect {path}: {e}; check its permissions or choose another directory") from e
    if not stat.S_ISDIR(st.st_mode):
        raise IpcError(f"{path} exists and is not a directory (or is a symbolic link); remove it or choose another directory")
    me = os.geteuid()
    if st.st_uid != me:
        raise IpcError(
            f"the directory {path} is owned by uid {st.st_uid}, not by this user (uid {me}): whoever owns it could read or block the loop; remove it (or chown it to uid {me}) or choose another directory"
        )
    mode = stat.S_IMODE(st.st_mode)
    if mode & 0o022:
        raise IpcError(f"the directory {path} has mode {mode:04o}: group or others can write to it; `chmod 700` it (or remove it)")


def _ensure_private_dir(path: str) -> None:
    try:
        os.makedirs(os.path.dirname(path) or "/", exist_ok=True)
        os.mkdir(path, 0o700)
    except FileExistsError:
        pass
    except OSError as e:
        raise IpcError(f"cannot create the directory {path}: {e}; check that its parent is writable") from e
    _verify_private_dir(path)


def private_dir() -> str:
    """This user's private directory, as the Rust side computes it (created if missing)."""
    runtime = os.environ.get("XDG_RUNTIME_DIR")
    if runtime and os.path.isabs(runtime):
        _verify_private_dir(runtime)
        d = os.path.join(runtime, "stabilizer")
    else:
        d = os.path.join(os.environ.get("TMPDIR") or "/tmp", f"stabilizer-{os.geteuid()}")
    _ensure_private_dir(d)
    return d


def root_path() -> str:
    """This user's iceoryx2 root path (with the trailing ``/``), created with mode 0700."""
    root = os.path.join(private_dir(), "iceoryx2")
    _ensure_private_dir(root)
    return root + "/"


def config(domain: Optional[str] = None, root: Optional[str] = None) -> Any:
    """An iceoryx2 ``Config`` for ``domain`` (``None``: the default one) of this
    user; ``root``: :func:`root_path`, if the caller already has it."""
    cfg = iox2.config.default()
    cfg.global_cfg.root_path = iox2.Path.new(root or root_path())
    cfg.global_cfg.prefix = iox2.FileName.new(prefix(domain))
    return cfg


def guard_management_segments(domain: Optional[str] = None, fix: bool = False) -> None:
    """iceoryx2's management segment (a node counter) is created mode 0666 so
    that users could share a domain; here domains are per user. One another
    user owns is refused (they could change it); with ``fix``, this user's
    own is made 0600."""
    pre = prefix(domain)
    try:
        names = os.listdir(SHM_DIR)
    except OSError:
        return
    me = os.geteuid()
    for name in names:
        if not (name.startswith(pre) and name.endswith(".global_mgmt")):
            continue
        path = os.path.join(SHM_DIR, name)
        try:
            st = os.lstat(path)
        except OSError:
            continue
        if st.st_uid != me:
            raise IpcError(
                f"{path}, iceoryx2's management segment of this user's domain, belongs to uid {st.st_uid}, not to this user (uid {me}): that user can change it; ask them (or root) to remove it, or use another domain"
            )
        if fix and stat.S_IMODE(st.st_mode) & 0o077:
            try:
                os.chmod(path, 0o600)
            except OSError:
                pass
