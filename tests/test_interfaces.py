"""safeplan_interfaces: the typed messages build, serialise exactly, and carry their ROS type hashes."""
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from rclpy.serialization import deserialize_message, serialize_message

from safeplan_interfaces.msg import (Action, ActionBatch, Intervention, InterventionBatch, PolicyInfo,
                                     PolicyInfoBatch, Recovery, Step, StepBatch)
from safeplan_shield import Reason

REPO = Path(__file__).resolve().parents[1]
SHARE = Path(sys.prefix) / "share" / "safeplan_interfaces" / "msg"


def step(copy: int) -> Step:
    msg = Step(copy=copy, episode=2**40 + copy, step=17, reward=-0.25, cost=0.75, terminated=False, truncated=True)
    msg.header.stamp.sec, msg.header.stamp.nanosec, msg.header.frame_id = 12, 345, "world"
    msg.feature = [0.0, 1.0, 0.5, 1e-300]
    msg.observation = [-1.5, 2.5]
    return msg


def test_a_step_batch_round_trips_through_the_cdr_serializer_exactly():
    batch = StepBatch(steps=[step(k) for k in range(4)])
    data = serialize_message(batch)
    back = deserialize_message(data, StepBatch)
    assert back == batch
    assert [s.copy for s in back.steps] == [0, 1, 2, 3]
    assert back.steps[3].episode == 2**40 + 3 and back.steps[0].truncated and not back.steps[0].terminated
    np.testing.assert_array_equal(np.asarray(back.steps[1].feature), [0.0, 1.0, 0.5, 1e-300])  # float64, bit for bit
    assert back.steps[2].header.frame_id == "world" and back.steps[2].header.stamp.nanosec == 345


@pytest.mark.parametrize("message", [
    ActionBatch(actions=[Action(copy=1, episode=3, step=4, action=[2.0]), Action(copy=0, episode=9, step=0, action=[-0.5, 0.25])]),
    InterventionBatch(interventions=[Intervention(copy=0, episode=1, step=5, reason=Intervention.REPLACED, cluster=-1,
                                                  candidates=7, proposed=[1.0], executed=[2.0])]),
    Recovery(source=2**48 - 1, reward=0.125, feature=[0.5] * 66, action=[3.0]),
    PolicyInfoBatch(infos=[PolicyInfo(copy=0, episode=1, step=2, log_prob=-1.6094379124341003, value=0.5,
                                      cost_value=0.25, policy_version=12)]),
], ids=lambda m: type(m).__name__)
def test_every_message_round_trips_exactly(message):
    assert deserialize_message(serialize_message(message), type(message)) == message


def test_intervention_reason_constants_name_every_shield_reason_in_order():
    constants = {name: getattr(Intervention, name) for name in
                 ("NOT_IN_DANGER", "PROPOSED_KEPT", "REPLACED", "NO_CANDIDATE", "RELEASED", "PLAN_STEP")}
    assert list(constants) == [reason.name for reason in Reason]
    assert list(constants.values()) == [0, 1, 2, 3, 4, 5]


@pytest.mark.parametrize("name", ["Step", "StepBatch", "ActionBatch", "InterventionBatch", "Recovery", "PolicyInfoBatch"])
def test_each_message_installs_its_definition_and_a_rihs01_type_hash(name):
    assert (SHARE / f"{name}.msg").read_text() == (REPO / "src/safeplan_interfaces/msg" / f"{name}.msg").read_text()
    hashes = json.loads((SHARE / f"{name}.json").read_text())["type_hashes"]
    own = [h["hash_string"] for h in hashes if h["type_name"] == f"safeplan_interfaces/msg/{name}"]
    assert len(own) == 1 and own[0].startswith("RIHS01_") and len(own[0]) == len("RIHS01_") + 64


def test_the_setup_script_does_not_rebuild_unchanged_messages():
    result = subprocess.run(["bash", "-c", f"source '{REPO}/scripts/setup_env.sh' && echo ready"],
                            capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, result.stderr[-2000:]
    assert result.stdout.strip().endswith("ready") and "building safeplan_interfaces" not in result.stdout
