"""`shiftfeel study --ray`: a Monte Carlo on a Ray head on 127.0.0.1 (2 CPUs), one worker killed mid-run, the
result equal to the local run's; an unreachable cluster is one error line."""

from __future__ import annotations

import csv
import os
import secrets
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pytest

ray = pytest.importorskip("ray")

RUNS = 2000
DURATION_S = 0.15
SEED = 11
BIN = Path(sys.executable).parent


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _session_of(pid: int) -> int | None:
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    return int(stat.rsplit(")", 1)[1].split()[3])  # fields after the name: state ppid pgrp session


def _running_task(session: int) -> int | None:
    """A worker of our head's session that is running a study task (Ray titles it `ray::_run_task`)."""
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            cmd = (entry / "cmdline").read_bytes()
        except OSError:
            continue
        if cmd.startswith(b"ray::_run_task") and _session_of(int(entry.name)) == session:
            return int(entry.name)
    return None


def _wait_for(condition, timeout_s: float, what: str):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = condition()
        if value:
            return value
        time.sleep(0.02)
    raise AssertionError(f"timed out waiting for {what}")


def _port_open(port: int) -> bool:
    try:
        with socket.create_connection(("127.0.0.1", port), timeout=0.5):
            return True
    except OSError:
        return False


def _study_argv(extra: list[str]) -> list[str]:
    study = f"study fwd-midsize --monte-carlo {RUNS} --duration {DURATION_S} --seed {SEED} --tolerance sync.cone_mu=0.1"
    return [str(BIN / "shiftfeel"), *study.split(), "--no-progress", *extra]


@pytest.mark.slow
def test_monte_carlo_on_ray_survives_a_killed_worker_and_equals_the_local_run(tmp_path):
    port = _free_port()
    temp = tempfile.mkdtemp(prefix="sfray-", dir="/tmp")  # short: Ray's socket paths must stay under 107 bytes
    env = dict(os.environ, RAY_AUTH_TOKEN=secrets.token_hex(32), RAY_USAGE_STATS_ENABLED="0")
    options = f"--head --block --node-ip-address=127.0.0.1 --port={port} --num-cpus=2 --include-dashboard=false"
    head_cmd = [str(BIN / "ray"), "start", *options.split(), f"--temp-dir={temp}", "--disable-usage-stats"]
    log = (tmp_path / "head.log").open("w")
    head = subprocess.Popen(head_cmd, env=env, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
    try:
        _wait_for(lambda: _port_open(port) or head.poll() is not None, 90, "the Ray head")
        assert head.poll() is None, (tmp_path / "head.log").read_text()[-2000:]
        out = tmp_path / "ray.csv"
        study = subprocess.Popen(
            _study_argv(["--ray", f"127.0.0.1:{port}", "--out", str(out)]),
            env=env,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        victim = _wait_for(lambda: _running_task(head.pid) or study.poll() is not None, 180, "a running study task")
        assert study.poll() is None, study.communicate()
        os.kill(victim, signal.SIGKILL)
        stdout, stderr = study.communicate(timeout=240)
        assert study.returncode == 0, stderr[-3000:]
        assert not Path(f"/proc/{victim}").exists() or _session_of(victim) is None
    finally:
        if head.poll() is None:
            os.killpg(head.pid, signal.SIGTERM)  # `ray start --block` stops its cluster on SIGTERM
            try:
                head.wait(timeout=60)
            except subprocess.TimeoutExpired:
                os.killpg(head.pid, signal.SIGKILL)
                head.wait(timeout=30)
        log.close()
        shutil.rmtree(temp, ignore_errors=True)

    local = tmp_path / "local.csv"
    done = subprocess.run(_study_argv(["--out", str(local)]), capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-3000:]
    with out.open() as f:
        ray_rows = list(csv.reader(f))
    with local.open() as f:
        local_rows = list(csv.reader(f))
    assert ray_rows[0] == local_rows[0] and len(ray_rows) == RUNS + 1
    a = np.array(ray_rows[1:], dtype=np.float64)
    b = np.array(local_rows[1:], dtype=np.float64)
    same_nan = np.isnan(a) == np.isnan(b)
    assert same_nan.all()
    np.testing.assert_allclose(np.nan_to_num(a), np.nan_to_num(b), rtol=1e-12, atol=0.0)


def test_an_unreachable_cluster_is_one_error_line():
    port = _free_port()  # nothing listens there
    done = subprocess.run(
        [str(BIN / "shiftfeel"), "study", "fwd-midsize", "--monte-carlo", "8", "--ray", f"127.0.0.1:{port}"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert done.returncode != 0
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: --ray 127.0.0.1:") and "no Ray cluster answers" in lines[0]
