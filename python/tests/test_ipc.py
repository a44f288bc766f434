"""The Python plant finds the loop where the Rust processes keep it: the
same iceoryx2 root path and prefix as `stabilizer ipc-config`, for the
default domain and a named one, with the same environment."""

from __future__ import annotations

import os
import stat
import subprocess
import sys
from typing import Dict, Optional

import pytest

from conftest import stabilizer_bin


def _rust_view(domain: Optional[str], env: Dict[str, str]) -> Dict[str, str]:
    args = [str(stabilizer_bin()), "ipc-config"] + (["--domain", domain] if domain else [])
    out = subprocess.run(args, capture_output=True, text=True, env=env, timeout=30, check=True)
    return dict(line.split(":", 1) for line in out.stdout.splitlines())


def _python_view(domain: Optional[str], env: Dict[str, str]) -> Dict[str, str]:
    probe = "import sys; from stabilizer_plant import ipc; d = sys.argv[1] or None; print(ipc.root_path()); print(ipc.prefix(d))"
    out = subprocess.run([sys.executable, "-c", probe, domain or ""], capture_output=True, text=True, env=env, timeout=30, check=True)
    root, prefix = out.stdout.split()
    return {"root path": root, "prefix": prefix}


@pytest.mark.parametrize("domain", [None, "lab-2"])
@pytest.mark.parametrize("runtime", [False, True])
def test_python_and_rust_agree_on_the_loops_iceoryx2_place(domain: Optional[str], runtime: bool, tmp_path) -> None:
    env = {k: v for k, v in os.environ.items() if k not in ("XDG_RUNTIME_DIR", "TMPDIR")}
    if runtime:
        run_dir = tmp_path / "runtime"
        run_dir.mkdir(mode=0o700)
        env["XDG_RUNTIME_DIR"] = str(run_dir)
    rust = {k.strip(): v.strip() for k, v in _rust_view(domain, env).items()}
    py = _python_view(domain, env)
    assert rust == py
    uid = os.geteuid()
    assert py["prefix"] == f"{domain or 'iox2'}.u{uid}_"
    if runtime:
        assert py["root path"] == f"{tmp_path}/runtime/stabilizer/iceoryx2/"
    root = py["root path"].rstrip("/")
    assert stat.S_IMODE(os.lstat(root).st_mode) == 0o700


def test_a_runtime_dir_others_can_write_is_refused(tmp_path) -> None:
    from stabilizer_plant import ipc

    open_dir = tmp_path / "open"
    open_dir.mkdir()
    os.chmod(open_dir, 0o777)
    old = os.environ.get("XDG_RUNTIME_DIR")
    os.environ["XDG_RUNTIME_DIR"] = str(open_dir)
    try:
        with pytest.raises(ipc.IpcError, match="0777"):
            ipc.root_path()
    finally:
        if old is None:
            del os.environ["XDG_RUNTIME_DIR"]
        else:
            os.environ["XDG_RUNTIME_DIR"] = old


def test_bad_domain_names_are_refused_as_in_rust() -> None:
    from stabilizer_plant import ipc

    for bad in ["", "a_b", "a.b", "iox2", "x" * 33]:
        with pytest.raises(ipc.IpcError):
            ipc.prefix(bad)
