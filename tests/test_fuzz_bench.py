"""bench/fuzz_bench.py's issue-20 attack rows, small: every attack is refused, nothing is applied."""
import sys
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("rclpy")
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))
import fuzz_bench  # noqa: E402

MEASURED = {"lost_while_contested"}  # a figure of the fail-closed choice, not an attack row


def test_every_issue_20_attack_is_refused_and_none_is_applied():
    tally = fuzz_bench.Tally()
    fuzz_bench.attacks_issue20(tally, np.random.default_rng(0), 20)
    fuzz_bench.attacks_checkpoints(tally, 1)
    fuzz_bench.attacks_records(tally, 3)
    rows = {(node, kind): row for node, kinds in tally.rows.items() for kind, row in kinds.items()}
    assert {kind for _, kind in rows} >= {
        "second_step_publisher", "hit_and_run_publisher", "batch_1e5_entries", "spoofed_fleet_source",
        "far_future_early_action", "episode_2^64-1", "out_of_box_action", "cmd_vel_huge_twist", "malicious_pickle",
        "fifo", "symlink_out", "oversized", "wrong_digest", "hostile_message_in_episode", "future_episode_ids",
        "forged_final_step"}
    for (node, kind), row in rows.items():
        if kind in MEASURED:
            continue
        assert row["sent"] > 0 and row["rejected"] == row["sent"] and row["applied"] == 0, (node, kind, dict(row))
