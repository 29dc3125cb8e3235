"""The suite's own isolation: every pytest-xdist worker talks DDS on a domain of its own."""
import os

from hypothesis import given, strategies as st

from conftest import worker_domain


@given(st.integers(1, 101), st.integers(2, 16))
def test_workers_of_one_run_get_distinct_domains_in_range(run_domain, workers):
    domains = [worker_domain(run_domain, f"gw{i}") for i in range(workers)]
    assert len(set(domains)) == workers and all(1 <= d <= 101 for d in domains)


def test_without_xdist_the_run_keeps_its_domain():
    assert worker_domain(42, "") == 42 and worker_domain(42, "master") == 42


def test_this_process_uses_its_workers_domain_on_loopback():
    assert os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] == "LOCALHOST"
    assert 1 <= int(os.environ["ROS_DOMAIN_ID"]) <= 101
