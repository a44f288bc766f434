"""The package's plants against the real service, as real processes over
real shared memory. Rates of 400 Hz and event waits keep these robust on a
loaded 2-core machine."""

from __future__ import annotations

import json
import signal
import subprocess
import time

import numpy as np
import pytest

from stabilizer_plant import LinearPlant, PlantError, Terminated, run

from conftest import REPO, python_plant

A = [[1.2, 0.1, 0.0], [0.0, 0.9, 0.2], [0.3, 0.0, 1.1]]
B = [[1.0, 0.0], [0.0, 1.0], [0.5, 0.5]]


def assert_every_step_counted(v: dict) -> None:
    c = v["step_latency"]
    count = v["latency_ns"]["count"]
    assert count == c["on_time"] + c["late"] + c["censored"] == v["steps"], c
    assert v["estimator"]["plant_timing"]["telemetry_lost"] == 0


def test_the_minimal_example_is_under_30_lines_and_is_stabilized(service) -> None:
    script = REPO / "examples" / "minimal_plant.py"
    assert len(script.read_text().splitlines()) < 30
    svc = service()
    plant = subprocess.run(python_plant(str(script), svc.loop), capture_output=True, text=True, timeout=90)
    v, err = svc.finish()
    assert plant.returncode == 0, plant.stderr
    assert "outcome='finished'" in plant.stdout, plant.stdout
    assert v["outcome"] == "finished", err
    assert v["stabilized"] is True, err
    assert (v["estimator"]["p"], v["estimator"]["r"]) == (3, 2)
    assert v["settled_rms_norm"] < 0.5, v["settled_rms_norm"]
    assert v["latency_source"] == "telemetry", err
    assert v["estimator"]["plant_timing"]["protocol_version"] == 3
    assert_every_step_counted(v)


def test_an_object_plant_in_this_process_reports_what_the_service_saw(service) -> None:
    svc = service()
    plant = LinearPlant(A, B, noise_std=0.01, seed=3)
    summary = run(plant, rate_hz=400, loop=svc.loop, verbose=False)
    v, err = svc.finish()
    assert summary.finished and v["outcome"] == "finished", err
    assert v["stabilized"] is True, err
    # The service saw every state the plant published before STOP, and
    # the plant's account of each step is the service's.
    c = v["step_latency"]
    published = summary.on_time + summary.late + summary.censored
    assert published == v["steps"] == summary.steps - summary.skipped_ticks, summary
    assert (summary.on_time, summary.late, summary.censored) == (c["on_time"], c["late"], c["censored"])
    assert summary.deadline_misses == v["deadline_misses"]
    assert summary.steps_with_learned_gain > 0
    assert summary.final_norm < 0.5
    assert summary.peak_norm > 1e3 * summary.final_norm


class FallingPlant(LinearPlant):
    """Terminates itself at step 120, in the middle of exploration."""

    def __init__(self) -> None:
        super().__init__(A, B, noise_std=0.01, seed=5)
        self.steps = 0

    def step(self, u: np.ndarray) -> np.ndarray:
        self.steps += 1
        x = super().step(u)
        if self.steps == 120:
            raise Terminated("x[2] left its range", state=x, code=3)
        return x


def test_a_plant_that_terminates_is_plant_terminated_and_never_stabilized(service) -> None:
    svc = service()
    summary = run(FallingPlant(), rate_hz=400, loop=svc.loop, verbose=False)
    v, err = svc.finish()
    assert summary.outcome == "terminated" and summary.termination_reason == "x[2] left its range"
    assert v["outcome"] == "plant_terminated", err
    assert v["stabilized"] is False and v["verdict"] == "not_stabilized", err
    assert "state coordinate 2 crossed its limit" in v["verdict_reason"], err
    assert v["controller"]["outcome"] == "plant_terminated"
    assert v["estimator"]["terminated"] == "state coordinate 2 crossed its limit"


def test_a_protocol_1_plant_is_answered_without_telemetry(service) -> None:
    svc = service()
    summary = run(LinearPlant(A, B, seed=4), rate_hz=400, loop=svc.loop, protocol_version=1, verbose=False)
    v, err = svc.finish()
    assert summary.finished and v["stabilized"] is True, err
    assert v["estimator"]["plant_timing"]["protocol_version"] == 1
    assert v["latency_source"] == "none"


def test_a_protocol_2_plant_on_the_16_slot_layout_keeps_its_telemetry(service) -> None:
    # An old plant (fixed 16-slot payloads on the version 1/2 services) is
    # still answered in its own layout, and its telemetry still counts
    # every step.
    svc = service()
    summary = run(LinearPlant(A, B, seed=6), rate_hz=400, loop=svc.loop, protocol_version=2, verbose=False)
    v, err = svc.finish()
    assert summary.finished and v["stabilized"] is True, err
    assert v["estimator"]["plant_timing"]["protocol_version"] == 2
    assert v["latency_source"] == "telemetry", err
    assert_every_step_counted(v)


def test_an_interrupted_plant_started_again_continues_the_run_as_a_new_session(service, tmp_path) -> None:
    svc = service()
    script = REPO / "examples" / "external_plant.py"
    first = subprocess.Popen(python_plant(str(script), "--loop", svc.loop), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    time.sleep(4.0)  # well into the exploration
    first.send_signal(signal.SIGINT)
    out1, err1 = first.communicate(timeout=20)
    assert first.returncode == 0, err1
    s1 = json.loads(out1)
    assert s1["outcome"] == "interrupted", s1
    report = tmp_path / "second.json"
    second = subprocess.run(python_plant(str(script), "--loop", svc.loop, "--report", str(report)), capture_output=True, text=True, timeout=90)
    assert second.returncode == 0, second.stderr
    s2 = json.loads(report.read_text())
    v, err = svc.finish()
    assert s2["finished"] and s2["session"] != s1["session"]
    assert v["outcome"] == "finished" and v["stabilized"] is True, err
    assert v["estimator"]["plant_restarts"] >= 1, v["estimator"]
    assert s2["final_norm"] < 0.5


def test_a_plant_suspended_and_resumed_goes_on_to_the_end_of_the_run(service, tmp_path) -> None:
    # Ctrl-Z and `fg` (or a debugger): SIGSTOP, then SIGCONT, which cuts the
    # plant's tick sleep short. That is no request to stop.
    svc = service()
    script = REPO / "examples" / "external_plant.py"
    report = tmp_path / "plant.json"
    plant = subprocess.Popen(python_plant(str(script), "--loop", svc.loop, "--report", str(report)), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    time.sleep(3.0)
    for _ in range(3):
        plant.send_signal(signal.SIGSTOP)
        time.sleep(0.03)
        plant.send_signal(signal.SIGCONT)
        time.sleep(0.3)
    _, err_p = plant.communicate(timeout=90)
    assert plant.returncode == 0, err_p
    s = json.loads(report.read_text())
    v, err = svc.finish()
    assert s["outcome"] == "finished" and s["finished"], s
    assert v["outcome"] == "finished" and v["stabilized"] is True, err
    assert v["estimator"]["plant_restarts"] == 0, v["estimator"]
    # Every state the estimator lacks is a tick the plant skipped while it
    # was stopped (stepped unpublished, under the gain in force): none was
    # published and then lost.
    assert v["lost_in_transport"] == 0, (v["lost_samples"], v["skipped_ticks"], err)
    assert v["skipped_ticks"] == s["skipped_ticks"] > 0, s


def test_no_service_is_a_clear_error_within_the_timeout() -> None:
    t = time.monotonic()
    with pytest.raises(PlantError, match="no controller and estimator on loop `py-nobody`.*stabilizer run --plant external"):
        run(LinearPlant(A, B), loop="py-nobody", connect_timeout=0.3, verbose=False)
    assert time.monotonic() - t < 5.0


def test_bad_arguments_say_what_to_do() -> None:
    with pytest.raises(PlantError, match="miss_policy 'later' is unknown: use 'gain', 'hold' or 'zero'"):
        run(LinearPlant(A, B), miss_policy="later")
    with pytest.raises(PlantError, match="out of range: protocol 3 carries 1..4096 states"):
        run(LinearPlant(np.eye(4097), np.ones((4097, 1))))
    with pytest.raises(PlantError, match="protocol 3 carries up to 4096"):
        run(LinearPlant(np.eye(17), np.ones((17, 1))), protocol_version=2)


def random_plant(n: int, r: int, unstable: int, seed: int) -> "tuple[np.ndarray, np.ndarray]":
    """The sweep's random family: an orthogonal eigenbasis, `unstable`
    modes with |lambda| in 1.15-1.35, the rest in (-0.9, 0.9), Gaussian B."""
    rng = np.random.default_rng(seed)
    q, _ = np.linalg.qr(rng.standard_normal((n, n)))
    lam = np.concatenate([rng.uniform(1.15, 1.35, unstable) * rng.choice([-1.0, 1.0], unstable), rng.uniform(-0.9, 0.9, n - unstable)])
    return q @ np.diag(lam) @ q.T, rng.standard_normal((n, r))


def test_a_64_state_plant_through_the_package_is_stabilized(service) -> None:
    # Protocol 3 carries the plant's 64 states as they are; the subspace
    # learner finds its 3 unstable modes.
    a, b = random_plant(64, 3, 3, seed=11)
    svc = service(["--exploration", "subspace", "--settle-steps", "600"])
    summary = run(LinearPlant(a, b, noise_std=1.0, seed=2), rate_hz=400, loop=svc.loop, verbose=False)
    v, err = svc.finish()
    assert summary.finished and v["outcome"] == "finished", err
    assert (v["estimator"]["p"], v["estimator"]["r"]) == (64, 3)
    assert v["stabilized"] is True, err
    # The truth, known here: the learned gain stabilizes the plant.
    gain = np.array(v["estimator"]["learned_gain"], dtype=float)
    assert max(abs(np.linalg.eigvals(a + b @ gain))) < 1.0
    assert_every_step_counted(v)


def test_with_miss_policy_gain_half_the_inputs_lost_still_close_the_loop(service, tmp_path) -> None:
    # The controller drops every second input on purpose ([faults]); the
    # plant applies L x (+ dither) with the gain in force itself, flags it,
    # and the estimator fits those pairs: the run learns and stabilizes as
    # if nothing was lost.
    cfg = tmp_path / "drop.toml"
    cfg.write_text("[faults]\ncontroller_drop_every = 2\n")
    svc = service(["--config", str(cfg), "--exploration", "bounded"])
    plant = LinearPlant(A, B, noise_std=0.01, seed=3)
    summary = run(plant, rate_hz=400, loop=svc.loop, verbose=False, miss_policy="gain")
    v, err = svc.finish()
    assert summary.finished and v["outcome"] == "finished", err
    assert v["stabilized"] is True, err
    # About half the steps missed, nearly all served by the fallback (the
    # first few, before any gain, were u = 0).
    assert summary.deadline_misses >= 0.45 * summary.steps, summary
    assert summary.fallback_steps >= summary.deadline_misses - 20, summary
    assert summary.fallback_refused_gains == 0
    # The service counted the flagged states, and fitted their pairs.
    # (A tick the plant was descheduled past is stepped unpublished, and
    # the state after it follows a gap: neither is a pair.)
    assert v["fallback_steps"] >= summary.fallback_steps - 2 * summary.skipped_ticks - 5, (v["fallback_steps"], summary)
    # Those during exploration were fitted (the learner explores for some
    # 20-30 steps here, half of them served by the plant).
    assert v["estimator"]["fallback_fitted"] >= 5, err
    assert v["estimator"]["off_schedule_pairs"] <= 20, err


def test_the_dither_is_the_protocols_reference_numbers() -> None:
    # docs/PROTOCOL.md's reference values, the same as the Rust ones.
    from stabilizer_plant.fallback import dither_normal

    assert abs(dither_normal(3, 10, 0) - 1.375247503789111) < 1e-14
    assert abs(dither_normal(3, 11, 0) + 1.375247503789111) < 1e-14
    assert abs(dither_normal(17, 5, 1) - 1.0888978633720496) < 1e-14


def test_a_plant_at_normal_priority_competing_with_busy_loops_still_learns(service) -> None:
    # A busy loop pinned to every CPU competes with this plant (this very
    # process, normal priority) and the service's processes. Misses and
    # skipped ticks happen; the plant serves them with the gain in force
    # (miss_policy "gain", the default), and nothing it published is lost.
    import os

    hogs = [subprocess.Popen(["taskset", "-c", str(c), "sh", "-c", "while :; do :; done"]) for c in range(os.cpu_count() or 1)]
    try:
        svc = service(["--exploration", "bounded"])
        summary = run(LinearPlant(A, B, noise_std=0.01, seed=4), rate_hz=400, loop=svc.loop, verbose=False)
        v, err = svc.finish()
    finally:
        for h in hogs:
            h.kill()
            h.wait()
    assert summary.finished and v["outcome"] == "finished", err
    assert v["stabilized"] is True, err
    assert summary.fallback_steps + 15 >= summary.deadline_misses, summary
    assert v["lost_in_transport"] == 0, (v["lost_samples"], v["skipped_ticks"], err)
