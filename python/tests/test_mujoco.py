"""A real physics plant: Gymnasium's MuJoCo cart-pole (InvertedPendulum-v5,
examples/mujoco_cartpole.py) against the real service with its defaults
and the plant's own limits (examples/mujoco_cartpole.toml), over iceoryx2.

What a user relies on here, run after run: the service's verdict agrees
with the plant's truth (a pole that fell is never "stabilized", and one
reported stabilized stayed up), a pole made to fall is reported
not stabilized, and the learner keeps the pole up, and commits its
learned gain before the budget, in at least 9 of 10 fixed seeds.
BENCHMARKS.md has the 20-seed figures.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from typing import Any, Dict, List, Tuple

import pytest

from conftest import REPO, stabilizer_bin

try:
    import gymnasium  # noqa: F401
    import mujoco  # noqa: F401
except ImportError:  # pragma: no cover - the test command installs them
    if os.environ.get("STABILIZER_REQUIRE_MUJOCO") == "1":
        raise
    pytest.skip("mujoco and gymnasium[mujoco] are not installed (scripts/test.sh installs them)", allow_module_level=True)

EXAMPLE = REPO / "examples" / "mujoco_cartpole.py"
CONFIG = REPO / "examples" / "mujoco_cartpole.toml"


def run_pole(tag: str, seed: int, plant_args: List[str] = [], config: Any = CONFIG) -> Tuple[Dict[str, Any], Dict[str, Any], str]:  # noqa: B006
    """One run: the service (defaults and the loop file `config`; the
    example announces its own limits unless told `--no-limits`) and the
    example plant. Returns the service's report, the plant's summary and
    the service's stderr."""
    loop = f"mj{os.getpid()}-{tag}-{seed}"
    svc_args = [str(stabilizer_bin()), "run", "--plant", "external", "--json", "--loop", loop, "--connect-timeout", "30", "--rate-hz", "100"]
    if config is not None:
        svc_args += ["--config", str(config)]
    svc = subprocess.Popen(svc_args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        plant = subprocess.run(
            [sys.executable, str(EXAMPLE), "--loop", loop, "--seed", str(seed)] + plant_args,
            capture_output=True, text=True, timeout=120,
        )
        out, err = svc.communicate(timeout=120)
    finally:
        if svc.poll() is None:
            svc.kill()
            svc.communicate()
    assert plant.returncode == 0, plant.stderr
    report = json.loads(out)
    summary = json.loads(plant.stdout.strip().splitlines()[-1])
    return report, summary, err


def assert_verdict_is_true(report: Dict[str, Any], pole: Dict[str, Any], err: str) -> None:
    if not pole["pole_up"]:
        assert report["verdict"] == "not_stabilized", err
        assert report["stabilized"] is False
    if report["stabilized"]:
        assert pole["pole_up"], err
        assert pole["max_abs_angle"] < 0.2


def test_the_pole_is_kept_up_and_learned_before_the_budget_and_the_verdict_never_lies() -> None:
    # The acceptance: no tuning flags, 10 fixed seeds, the pole up
    # in at least 9, the learned gain committed (confident) before the 2T
    # budget in those, and a verdict that agrees with the pole in all.
    runs = [run_pole("up", seed) for seed in range(1, 11)]
    up, learned_in_time = 0, 0
    for report, pole, err in runs:
        assert_verdict_is_true(report, pole, err)
        if pole["pole_up"]:
            up += 1
            assert report["outcome"] == "finished", err
            assert report["verdict"] in ("stabilized", "unknown"), err
            est = report["estimator"]
            assert est["noise_source"] == "learned", err
            # Nothing configured them: the plant announced its limits.
            assert est["limits_source"] == "plant", err
            assert report["controller"]["limits_source"] == "plant", err
            # The dither's ceiling in the plant's units (a tenth of 3 N),
            # and each exploration gain's own size, are in the log.
            assert "exploration dither at most [3.000e-1] per input" in err, err
            assert ", dither [" in err, err
            step = report.get("learned_applied_step")
            if est.get("confident") and step is not None and step < 2 * est["horizon"]:
                learned_in_time += 1
        else:
            # The environment's own termination reached the service.
            assert report["outcome"] == "plant_terminated", err
            assert pole["outcome"] == "terminated"
    summary = [(p["pole_up"], r["verdict"], r.get("learned_applied_step")) for r, p, _ in runs]
    # 59 of 60 seeds stayed up in BENCHMARKS.md's runs, every one of them
    # confident before the budget.
    assert up >= 9, summary
    assert learned_in_time >= 9, summary


def test_a_pole_made_to_fall_is_never_reported_stabilized() -> None:
    # No limits for the learner and no termination by the plant: the pole
    # falls onto its stop and lies there, bounded and quiet.
    report, pole, err = run_pole("fall", 1, ["--fall", "--no-limits", "--max-steps", "1500"], config=None)
    assert report["estimator"]["limits_source"] == "none", err
    assert not pole["pole_up"], "the pole was meant to fall"
    assert report["verdict"] == "not_stabilized", err
    assert report["stabilized"] is False
    assert report["verdict_reason"], err


def test_the_services_limits_win_over_the_announced_ones(tmp_path: Any) -> None:
    # The loop file's [limits] (looser on the cart) take precedence over
    # what the plant announces; both reports say so.
    cfg = tmp_path / "loop.toml"
    cfg.write_text("rate_hz = 100.0\n[limits]\nstate = [1.5, 0.2, 0.0, 0.0]\ninput = [3.0]\n")
    report, pole, err = run_pole("cfg", 2, config=cfg)
    assert report["estimator"]["limits_source"] == "config", err
    assert report["controller"]["limits_source"] == "config", err
    assert "configured [limits] win" in err, err
    assert_verdict_is_true(report, pole, err)
