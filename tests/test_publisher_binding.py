"""publisher_binding.StreamBinding: trust on first use, contested topics, sequence numbers (plain pytest)."""
from hypothesis import given, strategies as st

from safeplan_shield.core.publisher_binding import BINDING_CAUSES, StreamBinding, Writer, fully_qualified

SIM, ROGUE, NEW_SIM = Writer("01" * 16, "/robot0/sim_node"), Writer("02" * 16, "/evil"), Writer("03" * 16, "/robot0/sim_node")


def test_the_first_writer_is_bound_and_its_numbers_must_increase():
    binding = StreamBinding("/robot0/step")
    assert binding.admit([SIM], 1) is None and binding.just_bound and binding.bound == SIM
    assert binding.admit([SIM], 2) is None and not binding.just_bound
    assert binding.admit([SIM], 5) is None  # a gap: lost messages, still the bound writer
    assert binding.admit([SIM], 5) == "sequence_regressed" and binding.admit([SIM], 3) == "sequence_regressed"
    assert binding.rebinds == 1 and binding.refused == dict.fromkeys(BINDING_CAUSES, 0) | {"sequence_regressed": 2}


def test_while_a_second_writer_is_on_the_topic_every_message_is_refused_and_the_binding_stays():
    binding = StreamBinding("/robot0/step")
    for n in range(1, 101):
        assert binding.admit([SIM], n) is None
    results = [binding.admit([SIM, ROGUE], n) for n in (101, 1, 102, 2, 103)]  # the real next numbers are refused too
    assert results == ["foreign_publisher"] * 5 and binding.bound == SIM and binding.last_sequence == 100
    assert binding.admit([SIM], 104) is None  # the second writer left: the bound stream goes on


def test_a_hit_and_run_writer_that_left_before_its_message_was_read_is_refused_by_its_number():
    binding = StreamBinding("/robot0/step")
    for n in range(1, 11):
        binding.admit([SIM], n)
    assert binding.admit([SIM], 1) == "sequence_regressed"  # the graph shows only SIM again; the number gives it away
    assert binding.admit([SIM], 11) is None


def test_without_sequence_numbers_a_contested_topic_refuses_everything():
    binding = StreamBinding("/t")
    assert binding.admit([SIM], None) is None
    assert binding.admit([SIM, ROGUE], None) == "foreign_publisher"
    assert binding.admit([SIM], None) is None


def test_the_binding_resets_when_the_bound_writer_leaves_or_on_reset():
    binding = StreamBinding("/robot0/step")
    binding.admit([SIM], 1)
    binding.admit([SIM], 2)
    assert binding.admit([NEW_SIM], 1) is None and binding.just_bound and binding.bound == NEW_SIM  # a restarted sim
    assert binding.rebinds == 2
    binding.reset()
    assert binding.bound is None and binding.admit([NEW_SIM], 7) is None and binding.just_bound


def test_with_two_writers_and_no_binding_nothing_is_bound():
    binding = StreamBinding("/t")
    assert binding.admit([SIM, ROGUE], 1) == "ambiguous_publisher" and binding.bound is None
    assert binding.admit([], 1) == "ambiguous_publisher"
    assert binding.admit([SIM], 2) is None and binding.bound == SIM


def test_the_allowlist_names_nodes_or_gids():
    by_name = StreamBinding("/fleet", allowed=["/robot0/sim_node"])
    assert by_name.admit([ROGUE], 1) == "publisher_not_allowed" and by_name.bound is None
    assert by_name.admit([SIM], 1) is None
    by_gid = StreamBinding("/fleet", allowed=[NEW_SIM.gid])
    assert by_gid.admit([SIM], 1) == "publisher_not_allowed" and by_gid.admit([NEW_SIM], 1) is None


def test_fully_qualified_names():
    assert fully_qualified("/robot0", "sim_node") == "/robot0/sim_node" and fully_qualified("/", "x") == "/x"


@given(st.lists(st.tuples(st.sampled_from(["real", "rogue", "rogue_joins", "rogue_leaves"]), st.integers(1, 200)),
                max_size=80))
def test_property_no_message_is_admitted_while_a_second_writer_is_on_the_topic(events):
    binding, rogue_present, real = StreamBinding("/t"), False, 0
    for kind, number in events:
        if kind in ("rogue_joins", "rogue_leaves"):
            rogue_present = kind == "rogue_joins"
            continue
        if kind == "rogue" and not rogue_present:
            continue  # a message of a writer that left: test_a_hit_and_run_writer...
        writers = [SIM, ROGUE] if rogue_present else [SIM]
        real += 1
        cause = binding.admit(writers, real if kind == "real" else number)
        if rogue_present:
            assert cause in ("foreign_publisher", "ambiguous_publisher")
        elif kind == "real":
            assert cause is None and binding.bound == SIM
    assert binding.bound in (None, SIM)
