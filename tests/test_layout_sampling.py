"""NavigationTask.sample_positions tests blocks of draws against every placed position in one array
operation (issue 24: crowded layouts spent 13 of 18 s in the per-pair loop). It must draw and
accept exactly as the per-pair loop did, so every seeded layout stays the same."""
from types import SimpleNamespace

import numpy as np
from hypothesis import example, given, settings, strategies as st

from safeplan_sim.navigation import NavigationTask


def per_pair_reference(rng, extent, count, taken, keepout):
    """The loop as it was before issue 24."""
    placed = []
    for _ in range(count):
        for _attempt in range(1000):
            candidate = rng.uniform(-extent, extent, size=2)
            if all(np.hypot(*(candidate - other)) >= keepout for other in taken + placed):
                break
        placed.append(candidate)
    return placed


@settings(max_examples=60, deadline=None)
@given(st.integers(0, 2**32 - 1), st.integers(0, 25), st.floats(0.0, 1.5), st.floats(0.5, 3.0), st.integers(0, 4))
@example(7, 3, 1.5, 0.5, 2)  # nothing is ever clear: every position takes its 1,000th draw
@example(7, 20, 0.0, 1.0, 0)  # keepout 0: every first draw is clear
def test_the_same_draws_and_positions_as_the_per_pair_loop(seed, count, keepout, extent, n_taken):
    taken = list(np.random.default_rng(seed ^ 1).uniform(-extent, extent, size=(n_taken, 2)))
    reference_rng = np.random.default_rng(seed)
    task = SimpleNamespace(config=SimpleNamespace(placement_extent=extent), np_random=np.random.default_rng(seed))
    placed = NavigationTask.sample_positions(task, count, list(taken), keepout)
    expected = per_pair_reference(reference_rng, extent, count, list(taken), keepout)
    assert len(placed) == count and all((a == b).all() for a, b in zip(placed, expected))
    assert task.np_random.bit_generator.state == reference_rng.bit_generator.state  # no draw more or fewer
