"""publisher_binding.StreamBinding: trust on first use, contested topics, sequence numbers (plain pytest)."""
from hypothesis import given, strategies as st

from safeplan_shield.publisher_binding import BINDING_CAUSES, StreamBinding, Writer, fully_qualified

SIM, ROGUE, NEW_SIM = Writer("01" * 16, "/robot0/sim_node"), Writer("02" * 16, "/evil"), Writer("03" * 16, "/robot0/sim_node")


def test_the_first_writer_is_bound_and_its_numbers_must_increase():
    binding = StreamBinding("/robot0/step")
    assert binding.admit([SIM], 1) is None and binding.just_bound and binding.bound == SIM
    assert binding.admit([SIM], 2) is None and not binding.just_bound
    assert binding.admit([SIM], 5) is None  # a gap: lost messages, still the bound writer
    assert binding.admit([SIM], 5) == "sequence_regressed" and binding.admit([SIM], 3) == "sequence_regressed"
    assert binding.rebinds == 1 and binding.refused == dict.fromkeys(BINDING_CAUSES, 0) | {"sequence_regressed": 2}


def test_a_second_writer_is_refused_and_the_real_stream_loses_nothing():
    binding = StreamBinding("/robot0/step")
    for n in range(1, 101):
        assert binding.admit([SIM], n) is None
    real, rogue = iter(range(101, 131)), iter(range(1, 31))
    results = [(binding.admit([SIM, ROGUE], next(real)), binding.admit([SIM, ROGUE], next(rogue))) for _ in range(30)]
    assert all(r is None for r, _ in results) and all(f == "foreign_publisher" for _, f in results)
    assert binding.refused["foreign_publisher"] == 30 and binding.bound == SIM and binding.last_sequence == 130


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


@given(st.lists(st.tuples(st.booleans(), st.integers(1, 50)), max_size=60))
def test_property_a_foreign_writer_is_never_admitted_unless_it_hits_the_next_number(events):
    """Interleave the bound writer's increasing numbers with a rogue's arbitrary ones while both are on the
    topic: every admitted rogue message carried exactly last + 1, and the bound writer's are admitted unless the
    rogue took their number first."""
    binding = StreamBinding("/t")
    binding.admit([SIM], 1)
    real = 1
    for rogue_sends, number in events:
        last = binding.last_sequence
        if rogue_sends:
            cause = binding.admit([SIM, ROGUE], number)
            assert (cause is None) == (number == last + 1)
        else:
            real = max(real, last) + 1
            assert binding.admit([SIM, ROGUE], real) is None
        assert binding.last_sequence >= last

