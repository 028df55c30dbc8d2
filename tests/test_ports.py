"""The tests' port allocator (tests/_ports.py) keeps out of the kernel's way and its own."""

import socket

from _ports import BENCH_BLOCK, _ephemeral_first, free_bench_base, free_block, free_port


def test_ports_are_below_the_ephemeral_range_and_not_offered_twice_running():
    got = [free_port() for _ in range(50)] + [free_bench_base() + k for k in range(BENCH_BLOCK)]
    assert max(got) < _ephemeral_first()
    assert len(set(got)) == len(got)


def test_a_taken_port_is_skipped():
    base = free_block(4)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as held:
        held.bind(("127.0.0.1", base + 4))  # the next block's first port
        nxt = free_block(4)
        assert not (nxt <= base + 4 < nxt + 4)
