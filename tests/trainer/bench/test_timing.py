"""A cell's CPU time and its machine's speed (``trainer.bench.timing``)."""

from __future__ import annotations

import json
import time

import pytest

from trainer.bench.timing import REFERENCE_PROBE_S, SPEED_FILE, add_timing, cell_speed, cpu_seconds, sample_speed


def test_cpu_time_is_held_against_the_reference_machines_speed(tmp_path):
    """A cell's CPU time is scaled by its machine's speed (a probe run before each start)
    to the reference machine's: "25 min of one core here" means one machine kind, whose
    machines were 3.9× apart per core from one session to the next."""
    slow_then_fast = tmp_path / "a"
    slow_then_fast.mkdir()
    add_timing(slow_then_fast, wall=700, cpu=600, probe=REFERENCE_PROBE_S * 3)  # a machine 3× slower
    add_timing(slow_then_fast, wall=400, cpu=300, probe=REFERENCE_PROBE_S)
    assert cpu_seconds(slow_then_fast) == 900
    assert cpu_seconds(slow_then_fast, at_reference_speed=True) == pytest.approx(200 + 300)
    # One start on a machine whose speed was not measured: the scaled total is unknown.
    unmeasured = tmp_path / "b"
    unmeasured.mkdir()
    add_timing(unmeasured, wall=70, cpu=60, probe=None)
    add_timing(unmeasured, wall=70, cpu=60, probe=REFERENCE_PROBE_S)
    assert cpu_seconds(unmeasured) == 120 and cpu_seconds(unmeasured, at_reference_speed=True) is None
    # A cell's process samples its machine's speed as it runs; the grid keeps the median.
    stop = sample_speed(tmp_path / SPEED_FILE, every=0.01)
    deadline = time.monotonic() + 30
    try:
        while time.monotonic() < deadline:
            try:
                if len(json.loads((tmp_path / SPEED_FILE).read_text())) >= 3:
                    break
            except (OSError, ValueError):
                pass
            time.sleep(0.05)
    finally:
        stop()
    speed = cell_speed(tmp_path, fallback=None)
    assert speed is not None and 0 < speed < 10 and not (tmp_path / SPEED_FILE).exists()
    assert cell_speed(tmp_path, fallback=0.3) == 0.3  # no samples (the peer's cells): the grid's own probe
    # The scaling uses the reference value of the report's code, not the one of the run's.
    older = tmp_path / "c"
    older.mkdir()
    (older / "timing.json").write_text(json.dumps({"wall_s": 70, "cpu_s": 60, "starts": 1, "probe_s": [REFERENCE_PROBE_S / 2]}))
    assert cpu_seconds(older, at_reference_speed=True) == pytest.approx(120)
