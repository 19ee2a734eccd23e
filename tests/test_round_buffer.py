"""RoundBuffer: the buffer of not-yet-taken messages shared by the agent and env-server processes."""

from hypothesis import given
from hypothesis import strategies as st

from momarl.agent_node.runtime.process_frame import RoundBuffer


def test_stale_duplicate_overflow_and_take():
    b = RoundBuffer(capacity=2, passed=(0, 0))  # two buffered messages per sender
    assert b.offer((0, 0), 1, "x") == "stale"
    assert b.offer((1, 0), 1, "a") is None
    assert b.offer((1, 0), 1, "again") == "duplicate"
    assert b.offer((1, 0), 2, "b") is None
    assert b.offer((2, 0), 1, "c") is None
    assert b.offer((3, 0), 1, "d") == "overflow"  # sender 1 holds 2
    assert b.offer((3, 0), 2, "e") is None  # sender 2 holds 1: its own share is untouched
    assert b.get((1, 0)) == {1: "a", 2: "b"} and b.get((9, 9)) == {}
    assert b.take((1, 0)) == {1: "a", 2: "b"}
    assert b.size == 2 and b.offer((1, 0), 3, "late") == "stale"
    assert b.offer((3, 0), 1, "d") is None  # room again for sender 1
    b.skip_to((2, 5))
    assert b.size == 2 and b.get((2, 0)) == {} and b.take((3, 0)) == {1: "d", 2: "e"} and b.size == 0


def test_a_flooding_sender_cannot_crowd_out_the_others():
    """One neighbour filling the buffer with far-future positions (valid ones) leaves every other sender's
    messages, of the current round too, accepted."""
    b = RoundBuffer(capacity=100, passed=(0,))
    for k in range(1000):
        b.offer((10_000 + k,), 7, "flood")
    assert b.held[7] == 100 and b.size == 100
    for t in range(1, 50):
        assert b.offer((t,), 1, "honest") is None and b.offer((t,), 2, "honest") is None
        assert b.take((t,)) == {1: "honest", 2: "honest"}
    b.skip_to((20_000,))
    assert b.size == 0 and not b.slots and b.held[7] == 0

@given(st.lists(st.tuples(st.booleans(), st.integers(0, 6), st.integers(0, 3)), max_size=60))
def test_size_counts_exactly_what_is_buffered(ops):
    """Against a plain model: size == number of buffered messages, each sender's count within capacity, nothing at
    or before `passed` is kept."""
    b = RoundBuffer(capacity=2, passed=(0,))
    for is_take, t, src in ops:
        if is_take:
            b.take((t,))
        else:
            b.offer((t,), src, (t, src))
        assert b.size == sum(len(v) for v in b.slots.values())
        for s in range(4):
            assert b.held[s] == sum(s in v for v in b.slots.values()) <= 2
        assert all(k > b.passed for k, v in b.slots.items() if v)


def test_newest_is_the_latest_position_offered_even_when_refused():
    b = RoundBuffer(capacity=1, passed=(0,))
    assert b.newest is None
    assert b.offer((2,), 0, "a") is None
    assert b.offer((5,), 0, "b") == "overflow"  # refused, but it says where the sender is
    assert b.offer((0,), 0, "c") == "stale"
    assert b.newest == (5,)
