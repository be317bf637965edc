"""`preflab up` checks everything before it starts anything, and says which part failed.

Real subprocesses of ``python -m preflab up`` on a fresh data dir; none of these starts
the trainer (which loads torch), so they are quick. The full run is in test_up.py.
"""

from __future__ import annotations

import datetime as dt
import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest

from tests.conftest import free_port


def up_env(data_dir: Path) -> dict[str, str]:
    env = dict(os.environ, PREFLAB_DATA_DIR=str(data_dir), MUJOCO_GL="egl")
    for key in ("PREFLAB_DATABASE_URL", "PREFLAB_SECRET", "PREFLAB_DEV", "PREFLAB_PORT"):
        env.pop(key, None)  # the embedded default
    return env


def run_up(data_dir: Path, *args: str, timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "preflab", "up", *args], env=up_env(data_dir),
                          capture_output=True, text=True, timeout=timeout)  # fmt: skip


def assert_refused(proc: subprocess.CompletedProcess, says: str) -> None:
    out = proc.stdout + proc.stderr
    assert proc.returncode != 0, out
    assert says in out, out
    assert "preflab is up" not in out and "Traceback" not in out, out


@pytest.mark.parametrize(
    "args, says",
    [
        (["--teacher", "oracel"], "unknown teacher 'oracel'; choose one of oracle, stoc"),
        (["--env", "Hoper-v5"], "unknown gymnasium env id 'Hoper-v5' (did you mean 'Hopper-v5'?)"),
        (["--env", "CartPole-v1"], "'CartPole-v1' is not a MuJoCo env"),
        (["--set", "labels=-3"], "labels: Input should be greater than or equal to 1"),
        (["--set", "lables=300"], "unknown setting(s) lables"),
        (["--set", "ppo_lr=NaN"], "NaN"),
        (["--experiment", "a\tb"], "--experiment 'a\\tb' is refused: it holds the control character '\\t'"),
        (["--experiment", "x" * 101], "at most 100 characters"),
        (["--env", "Walker2d-v5"], "preflab bundles no demos for 'Walker2d-v5'"),
        (["--demos", "/nonexistent/demos.npz"], "--demos /nonexistent/demos.npz does not exist"),
    ],
)
def test_up_refuses_bad_arguments_before_starting_or_writing_anything(tmp_path, args, says):
    data = tmp_path / "data"
    assert_refused(run_up(data, "--port", str(free_port()), *args), says)
    assert not data.exists()  # no data dir, database, secret or token file


def test_up_on_a_taken_port_names_the_port_and_starts_nothing(tmp_path):
    data = tmp_path / "data"
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        proc = run_up(data, "--port", str(port))
    assert proc.returncode == 1
    assert_refused(proc, f"Port {port} on 127.0.0.1 is taken")
    assert not data.exists()


def test_up_refuses_to_start_a_second_worker_on_an_experiment_being_trained(tmp_path):
    """A live lease held by another worker is found before the server starts."""
    from sqlalchemy import create_engine, text

    data = tmp_path / "data"
    env = up_env(data)
    subprocess.run([sys.executable, "-m", "preflab", "db", "upgrade"], env=env, check=True, capture_output=True)
    created = subprocess.run([sys.executable, "-m", "preflab", "experiment", "create", "--name", "hopper", "--env", "Hopper-v5"],
                             env=env, capture_output=True, text=True)  # fmt: skip
    assert created.returncode == 0, created.stderr
    now = dt.datetime.now(dt.timezone.utc)
    engine = create_engine(f"sqlite:///{data / 'preflab.db'}")
    with engine.begin() as conn:
        conn.execute(
            text("INSERT INTO worker_state (experiment_id, worker_id, lease_until, heartbeat_at, phase, info) "
                 "VALUES (1, 'elsewhere:4242:abcdef', :until, :now, 'PPO round 2', '{}')"),
            {"until": now + dt.timedelta(seconds=60), "now": now},
        )  # fmt: skip
    engine.dispose()
    port = free_port()
    proc = run_up(data, "--port", str(port))
    assert_refused(proc, "A trainer worker is already running for experiment 'hopper': elsewhere:4242:abcdef")
    assert "--no-worker" in proc.stderr
    assert not (data / "tokens.json").exists()  # nothing prepared
    with socket.socket() as probe:  # the server never started
        probe.bind(("127.0.0.1", port))


def _start_up(data: Path, port: int, log: Path) -> subprocess.Popen:
    """`preflab up --no-worker` in its own process group, once it has printed its banner."""
    up = subprocess.Popen(
        [sys.executable, "-m", "preflab", "up", "--no-worker", "--port", str(port)],
        env=up_env(data), stdout=open(log, "wb"), stderr=subprocess.STDOUT, start_new_session=True,
    )  # fmt: skip
    deadline = time.monotonic() + 120
    while "preflab is up." not in log.read_text():
        if up.poll() is not None or time.monotonic() >= deadline:
            if up.poll() is None:
                os.killpg(up.pid, signal.SIGKILL)
            raise AssertionError(log.read_text())
        time.sleep(0.3)
    return up


def test_a_second_up_on_a_data_dir_in_use_says_where_the_first_runs_and_changes_nothing(tmp_path):
    data = tmp_path / "data"
    port = free_port()
    log = tmp_path / "first.log"
    first = _start_up(data, port, log)
    try:
        tokens = (data / "tokens.json").read_bytes()
        files = sorted(p.name for p in data.iterdir())

        second = run_up(data, "--port", str(free_port()), "--experiment", "other", "--teacher", "oracle")
        assert second.returncode == 1
        assert_refused(second, f"preflab up is already running on the data dir {data.resolve()}: pid {first.pid}, "
                               f"serving http://127.0.0.1:{port}")  # fmt: skip
        assert "Nothing was changed" in second.stderr
        # Nothing changed: the same tokens and files, no second experiment, the first still serving.
        assert (data / "tokens.json").read_bytes() == tokens
        assert sorted(p.name for p in data.iterdir()) == files
        admin = {"Authorization": f"Bearer {json.loads(tokens)['operator']}"}
        names = [e["name"] for e in httpx.get(f"http://127.0.0.1:{port}/api/v1/experiments", headers=admin).json()["data"]]
        assert names == ["hopper"]
    finally:
        os.killpg(first.pid, signal.SIGTERM)
        try:
            first.wait(60)
        except subprocess.TimeoutExpired:
            os.killpg(first.pid, signal.SIGKILL)
    assert first.returncode == 0, log.read_text()[-3000:]
    # Once the first has stopped, the data dir is free again: the lock went with it.
    assert_refused(run_up(data, "--port", str(free_port()), "--teacher", "oracel"), "unknown teacher")


def test_up_stops_everything_and_exits_1_naming_the_part_that_stopped(tmp_path):
    data = tmp_path / "data"
    port = free_port()
    log = tmp_path / "up.log"
    up = _start_up(data, port, log)
    try:
        children = Path(f"/proc/{up.pid}/task/{up.pid}/children").read_text().split()
        assert len(children) == 1  # the server
        os.kill(int(children[0]), signal.SIGKILL)
        up.wait(60)
    finally:
        if up.poll() is None:
            os.killpg(up.pid, signal.SIGKILL)
    assert up.returncode == 1
    assert "The server exited with code -9; stopped the others." in log.read_text()


def test_preflab_up_names_and_describes_a_new_experiment_by_its_env() -> None:
    """`preflab up --env Humanoid-v5` used to make an experiment named hopper whose
    labellers were told to hop."""
    from preflab.commands.up import default_experiment

    assert default_experiment("Hopper-v5") == ("hopper", "Hop forward as fast as possible without falling over.")
    assert default_experiment("Humanoid-v5") == ("humanoid", "Walk forward as fast as possible without falling over.")
    name, task = default_experiment("Walker2d-v5")
    assert name == "walker2d" and "hop" not in task.lower()
