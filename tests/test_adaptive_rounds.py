"""The adaptive round schedule (Deadlines.round_schedule = "adaptive"), in virtual time (ManualClock):

- RetransmitTimer against RFC 6298's arithmetic written out by hand, its floor, ceiling and back-off;
- the round scheduler's deadline follows a shifting delay distribution and backs off under loss;
- a message that comes after its round closed is handed to the state machine in a later round of the same group
  (ratio consensus run, relay phase), never across groups, never older than what was already used;
- ratio consensus whose messages arrive late by whole rounds (what the scheduler then delivers) keeps the mass
  invariant and reaches the exact average.
"""

from __future__ import annotations

import numpy as np
import pytest
from test_agent_host import Part

from momarl.agent_node.adaptive import RetransmitTimer
from momarl.agent_node.runtime import protocol as P
from momarl.agent_node.runtime.links import LivelinessChange
from momarl.agent_node.runtime.netmodels import Deadlines
from momarl.coordinator_free.agent import NeighbourRequest
from momarl.coordinator_free.consensus import RatioConsensus
from momarl.coordinator_free.graph import build_graph
from momarl.coordinator_free.params import AlgorithmParams
from momarl.coordinator_free.schedule import MessageSchedule

# The shape of a consensus value with the default parameters ((2M,): y and lambda_{t-1}, lambda_consensus)
V = MessageSchedule.of(AlgorithmParams(), 2, 2).consensus_shape(3)


def test_retransmit_timer_is_rfc_6298():
    t = RetransmitTimer(floor_s=0.0, ceiling_s=100.0, initial_s=1.0, granularity_s=0.0)
    assert t.rto == 1.0  # before the first sample
    srtt = rttvar = None
    for r in (0.1, 0.3, 0.2, 0.25, 0.9):
        t.sample(r)
        if srtt is None:
            srtt, rttvar = r, r / 2
        else:  # RFC 6298 2.3: RTTVAR first, with the old SRTT
            rttvar = 0.75 * rttvar + 0.25 * abs(srtt - r)
            srtt = 0.875 * srtt + 0.125 * r
        assert t.srtt == pytest.approx(srtt) and t.rto == pytest.approx(srtt + 4 * rttvar)
    t.miss()
    assert t.rto == pytest.approx(2 * (srtt + 4 * rttvar))
    clamped = RetransmitTimer(floor_s=0.002, ceiling_s=0.05, initial_s=1.0)
    assert clamped.rto == 0.05
    for _ in range(20):
        clamped.sample(0.0)
    assert clamped.rto == 0.002
    for _ in range(20):
        clamped.miss()
    assert clamped.rto == pytest.approx(2 * 0.002)  # bounded back-off: MAX_BACKOFF (2) x the measured RTO
    slow = RetransmitTimer(floor_s=0.002, ceiling_s=0.05, initial_s=0.003)
    for _ in range(5):
        slow.miss()
    assert slow.rto == 0.05  # before any measurement it doubles up to the ceiling, and never past it


def test_a_late_message_moves_the_deadline_only_if_its_one_way_delay_grew():
    t = RetransmitTimer(floor_s=0.0, ceiling_s=100.0, initial_s=1.0, granularity_s=0.0)
    offset = 1234.5  # the two clocks' offset: only changes of the one-way delay count
    owd, owdvar = None, 0.0
    for r, d in ((0.010, 0.004), (0.012, 0.005), (0.011, 0.004), (0.010, 0.005)):
        t.sample(r)
        t.one_way(offset + d)
        if owd is None:
            owd = offset + d
        else:  # the RFC 6298 arithmetic, on the one-way delay
            owdvar = 0.75 * owdvar + 0.25 * abs(owd - (offset + d))
            owd = 0.875 * owd + 0.125 * (offset + d)
        assert t.owd == pytest.approx(owd) and t.owdvar == pytest.approx(owdvar)
    rto, srtt = t.rto, t.srtt
    t.late(owd + 0.5 * 4 * owdvar)  # late, but its link as fast as ever (its sender sent late): no change
    assert (t.rto, t.srtt, t.shifts) == (rto, srtt, 0)
    t2 = RetransmitTimer(floor_s=0.0, ceiling_s=100.0, initial_s=1.0, granularity_s=0.0)
    for r, d in ((0.010, 0.004), (0.012, 0.005), (0.011, 0.004), (0.010, 0.005)):
        t2.sample(r)
        t2.one_way(offset + d)
    t2.late(t2.owd + 0.040)  # the link got 40 ms slower: SRTT moves by that much, as one RFC 6298 sample
    ref = RetransmitTimer(floor_s=0.0, ceiling_s=100.0, initial_s=1.0, granularity_s=0.0)
    for r in (0.010, 0.012, 0.011, 0.010):
        ref.sample(r)
    ref.sample(ref.srtt + 0.040)
    assert t2.shifts == 1 and t2.rto == pytest.approx(ref.rto) and t2.rto > rto + 0.040


LOSSY = {"links": {"drop": 0.3}}  # RTO deadlines apply to links the fault model can drop (the tests deliver by hand)


def _adaptive_part(faults=LOSSY, **dl):
    return Part(faults=faults, dl=Deadlines(round_schedule="adaptive", adaptive_min_ms=1.0, adaptive_initial_ms=50.0,
                                            **dl),
                params={"k_lambda": 10, "consensus_rounds": 40})


Y = {"sy": np.ones(V), "sz": 1.0}


def _round(p, rnd, delays, t=1, phase="alg2"):
    """One round of agent 1; neighbour j's message comes delays[j] s after the round starts (None: lost)."""
    start = p.clock.now()
    for j, d in delays.items():
        if d is not None:
            p.nb(j, t, phase, rnd, {"sy": np.full(V, rnd + 1.0), "sz": rnd + 1.0}, at=start + d)
    got = p.rounds.round(NeighbourRequest(t, phase, rnd, {0: Y, 2: Y}))
    return got, p.clock.now() - start


def test_deadline_follows_a_shifting_delay_distribution_and_backs_off_under_loss():
    p = _adaptive_part()
    rng = np.random.default_rng(0)
    for rnd in range(30):  # about 5 ms
        got, _ = _round(p, rnd, {0: 0.004 + 0.002 * rng.random(), 2: 0.005})
        assert set(got) == {0, 2}
    fast = p.rounds.timers[0].rto
    assert 0.005 < fast < 0.012
    for rnd in range(30, 70):  # the delays shift to about 20 ms, more than one back-off covers: the late messages'
        # one-way delays show it, the deadline follows, nothing more is missed
        got, _ = _round(p, rnd, {0: 0.019 + 0.002 * rng.random(), 2: 0.005})
    assert set(got) == {0, 2} and 0.02 < p.rounds.timers[0].rto < 0.035
    assert p.counters.c["round_deadline_misses"] <= 3  # a few while it adapted upwards
    misses0 = p.counters.c["round_deadline_misses"]
    before = p.rounds.timers[0].rto
    got, waited = _round(p, 70, {0: None, 2: 0.005})  # lost: the round closes at the deadline, no longer
    assert set(got) == {2} and waited == pytest.approx(before)
    assert p.rounds.timers[0].rto == pytest.approx(2 * before)  # backed off
    got, waited = _round(p, 71, {0: None, 2: 0.005})  # and again: the back-off is bounded at 2x the measured RTO
    assert waited == pytest.approx(2 * before) and p.rounds.timers[0].rto == pytest.approx(2 * before)
    assert p.counters.c["round_deadline_misses"] == misses0 + 2
    got, _ = _round(p, 72, {0: 0.02, 2: 0.005})  # it comes again: recomputed from the measurements
    assert set(got) == {0, 2} and p.rounds.timers[0].rto < 2 * before


def test_late_senders_do_not_raise_the_deadline_a_slower_link_does():
    """Messages that miss their rounds because their sender sent them late (it waited for a lost message) look like
    messages on a slower link to arrival times alone; their one-way delay tells the two apart."""
    p = _adaptive_part()
    for rnd in range(20):
        _round(p, rnd, {0: 0.003, 2: 0.003})
    timer = p.rounds.timers[0]
    base = timer.base_rto
    assert timer.shifts == 0 and base < 0.008
    for rnd in range(20, 50):  # neighbour 0 sends each message 20 ms into the round: every one comes late
        start = p.clock.now()
        p.nb(0, 1, "alg2", rnd, Y, at=start + 0.023, sent=start + 0.020)
        p.nb(2, 1, "alg2", rnd, Y, at=start + 0.003)
        got = p.rounds.round(NeighbourRequest(1, "alg2", rnd, {0: Y, 2: Y}))
        assert 0 not in got or p.counters.c["late_used"] > 0
        assert timer.rto <= 2 * base + 1e-12  # the bounded back-off, no more
    assert p.counters.c["late_received"] >= 20 and timer.shifts == 0 == p.counters.c["deadline_shifts"]
    for rnd in range(50, 80):  # now the link is 30 ms slower, its sender on time: the deadline follows
        got, _ = _round(p, rnd, {0: 0.033, 2: 0.003})
    assert timer.shifts >= 1 and timer.rto > 0.033 and set(got) == {0, 2}
    assert p.counters.c["deadline_shifts"] == timer.shifts  # counted (the agent summary's counters)


def test_a_late_message_is_used_in_a_later_round_of_its_run_only():
    p = _adaptive_part()
    p.rounds.late.clear()
    for rnd in range(10):
        _round(p, rnd, {0: 0.003, 2: 0.003})
    rto = p.rounds.timers[0].rto
    # round 10: neighbour 0's message comes after the round closed, during round 11, in which its own is lost
    start = p.clock.now()
    p.nb(0, 1, "alg2", 10, {"sy": np.full(V, 11.0), "sz": 11.0}, at=start + rto + 0.003)
    p.nb(2, 1, "alg2", 10, Y, at=start + 0.001)
    got = p.rounds.round(NeighbourRequest(1, "alg2", 10, {0: Y, 2: Y}))
    assert set(got) == {2}
    p.nb(2, 1, "alg2", 11, Y, at=p.clock.now() + 0.001)
    got = p.rounds.round(NeighbourRequest(1, "alg2", 11, {0: Y, 2: Y}))
    assert set(got) == {0, 2} and got[0]["sz"] == 11.0  # the late running sums stand in for the lost ones
    assert p.counters.c["late_received"] == 1 and p.counters.c["late_used"] == 1
    L = p.cfg.params.consensus_rounds  # a late message belongs to its consensus run of L rounds
    assert p.rounds.schedule.absorb_group("alg2", 11) == ("alg2", 11 // L)
    assert p.rounds.schedule.absorb_group("alg2", 0) != p.rounds.schedule.absorb_group("alg2", L)


def test_late_messages_never_cross_a_consensus_run_and_metropolis_never_absorbs():
    p = _adaptive_part()
    L = p.cfg.params.consensus_rounds
    for rnd in range(L - 1):
        _round(p, rnd, {0: 0.002, 2: 0.002})
    start = p.clock.now()
    p.nb(0, 1, "alg2", L - 1, {"sy": np.full(V, 9.0), "sz": 9.0}, at=start + 1.0)  # far too late
    p.nb(2, 1, "alg2", L - 1, Y, at=start + 0.001)
    p.rounds.round(NeighbourRequest(1, "alg2", L - 1, {0: Y, 2: Y}))
    p.clock.advance_to(p.clock.now() + 2.0)
    p.receiver.drain()  # the late one is in, for run 0
    assert p.counters.c["late_received"] == 1
    p.nb(2, 1, "alg2", L, Y, at=p.clock.now() + 0.001)
    got = p.rounds.round(NeighbourRequest(1, "alg2", L, {0: Y, 2: Y}))  # run 1: 0's message lost
    assert set(got) == {2} and p.counters.c["late_used"] == 0
    m = Part(faults=None, dl=Deadlines(round_schedule="adaptive"))
    assert m.rounds.schedule.absorb_group("alg2", 3) is not None
    metropolis = load_metropolis_schedule()
    assert metropolis.absorb_group("alg2", 3) is None and metropolis.absorb_group("relay", 0) == ("relay",)


def load_metropolis_schedule():
    from momarl.agent_node.runtime.config import load_config
    from momarl.coordinator_free.schedule import MessageSchedule

    cfg = load_config(None, {"params": {"consensus_protocol": "metropolis"}})
    return MessageSchedule.of(cfg.params, 18, 4)


def test_lockstep_schedule_waits_for_every_live_neighbour_and_keeps_late_ones_stale():
    p = Part(dl=Deadlines(round_schedule="lockstep", neighbour_round_timeout_s=5.0))
    got, waited = _round(p, 0, {0: 3.0, 2: 0.001})
    assert set(got) == {0, 2} and waited == pytest.approx(3.0)  # waits as long as it takes (up to the net)
    got, waited = _round(p, 1, {0: 7.0, 2: 0.001})
    assert set(got) == {2} and waited == pytest.approx(5.0)
    p.clock.advance_to(p.clock.now() + 3.0)
    p.receiver.drain()
    assert p.counters.c["stale"] == 1 and p.counters.c["late_received"] == 0


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_ratio_consensus_with_late_deliveries_reaches_the_exact_average(seed):
    """Every message is lost with probability 0.3 or delayed by 0-3 rounds; a receiver gets, per neighbour, the
    newest message that has arrived (what the adaptive scheduler hands over). The mass invariant holds in every
    round and y_i / z_i reaches the exact average."""
    rng = np.random.default_rng(seed)
    g = build_graph("ring", 8)
    x0 = rng.normal(size=(8, 3))
    agents = [RatioConsensus(i, g.neighbours(i), x0[i]) for i in range(8)]
    in_flight: list[tuple[int, int, int, dict]] = []  # (due round, src, dst, message)
    newest: dict[tuple[int, int], float] = {}
    rounds = 400
    for r in range(rounds):
        for a in agents:
            msg = a.message()
            msg = {"sy": msg["sy"].copy(), "sz": msg["sz"]}
            for j in a.neighbours:
                if r < rounds - 40 and rng.random() < 0.3:
                    continue  # lost (the last 40 rounds deliver, so every link delivers again)
                in_flight.append((r + int(rng.integers(0, 4)), a.id, j, msg))
        due = [m for m in in_flight if m[0] <= r]
        in_flight = [m for m in in_flight if m[0] > r]
        for a in agents:
            per_src = {}
            for _, src, dst, msg in due:
                if dst == a.id and (src not in per_src or msg["sz"] > per_src[src]["sz"]):
                    per_src[src] = msg
            a.receive(per_src)
            for src, msg in per_src.items():
                newest[(src, a.id)] = max(newest.get((src, a.id), 0.0), msg["sz"])
        # mass invariant: sum of masses + what is on the links (sent running sum - received running sum)
        mass_y = sum(a.y for a in agents) + sum(a.sigma_y - b.rho_y[a.id] for a in agents for b in agents
                                               if a.id in b.neighbours)
        mass_z = sum(a.z for a in agents) + sum(a.sigma_z - b.rho_z[a.id] for a in agents for b in agents
                                               if a.id in b.neighbours)
        assert np.allclose(mass_y, x0.sum(axis=0), atol=1e-9) and mass_z == pytest.approx(8.0)
    est = np.stack([a.estimate() for a in agents])
    assert np.abs(est - x0.mean(axis=0)).max() < 1e-6


def test_a_link_the_fault_model_cannot_drop_waits_up_to_the_crash_bound_then_rto_until_it_sends_again():
    """Fault-free, a message that has not come is late, not lost: the round waits for it (as lockstep does), at most
    neighbour_round_timeout_s (the crash bound). A neighbour silent that long (stopped, hung, cut off) gets RTO
    deadlines, so it costs the crash bound once, until a message of its comes again."""
    p = _adaptive_part(faults=None, neighbour_round_timeout_s=5.0)
    for rnd in range(10):
        _round(p, rnd, {0: 0.003, 2: 0.003})
    assert p.rounds.timers[0].rto < 0.05
    got, waited = _round(p, 10, {0: None, 2: 0.003})  # silent: the crash bound, then RTO deadlines
    assert set(got) == {2} and waited == pytest.approx(5.0) and p.rounds.suspect == {0}
    rto = p.rounds.timers[0].rto
    got, waited = _round(p, 11, {0: None, 2: 0.003})
    assert set(got) == {2} and waited == pytest.approx(rto) and rto < 0.05
    got, waited = _round(p, 12, {0: 0.004, 2: 0.003})  # it sends again: waited for again
    assert set(got) == {0, 2} and not p.rounds.suspect
    got, waited = _round(p, 13, {0: 3.0, 2: 0.003})  # far beyond its RTO: still waited for
    assert set(got) == {0, 2} and waited == pytest.approx(3.0)
    assert p.counters.c["missing_messages"] == 2 == p.counters.c["missing_late"]
    assert p.counters.c["suspected"] == 1


def test_rto_deadlines_only_on_the_links_and_iterations_the_fault_model_can_drop():
    """can_drop is per directed link and per iteration (per-link drops, scheduled partitions), the same pure
    function of the fault configuration in every agent; a missing message is counted by why it is missing."""
    faults = {"per_link": {"0->1": {"drop": 0.3}, "1->2": {"drop": 0.5}}, "links": {"delay_ms": 1.0},
              "partitions": [{"start": 2, "end": 3, "links": [[1, 2]]}]}
    p = _adaptive_part(faults=faults, neighbour_round_timeout_s=5.0)
    assert p.rounds.droppy(1) == {0} and p.rounds.droppy(2) == {0, 2} and p.rounds.droppy(3) == {0}
    for rnd in range(5):
        _round(p, rnd, {0: 0.003, 2: 0.003})
    got, waited = _round(p, 5, {0: None, 2: 1.0})  # 0 -> 1 may drop: its RTO; 2 -> 1 cannot: waited for
    assert set(got) == {2} and waited == pytest.approx(1.0)
    got, waited = _round(p, 6, {0: 0.003, 2: None})
    assert set(got) == {0} and waited == pytest.approx(5.0)  # the crash bound: 2 is late, not dropped
    fm = p.rounds.fault_model()
    drops = [r for r in range(7, 200) if fm.dropped(0, 1, 1, "alg2", r)]
    assert drops and fm.take_tally().total("dropped") == 0  # the receiver's question is not a send: no tally
    r = drops[0]
    _round(p, r, {0: None, 2: 0.003})
    by = p.rounds.counters.c
    d5 = int(fm.dropped(0, 1, 1, "alg2", 5))  # round 5's missing message of 0: dropped by the model, or late
    assert (by["missing_drop"], by["missing_late"], by["missing_gone"]) == (1 + d5, 2 - d5, 0)
    p.peers.update(LivelinessChange(P.live_key("r", "alive", 2), False))  # 2 leaves: not waited for, "gone"
    got, waited = _round(p, r + 1, {0: 0.003})
    assert set(got) == {0} and waited == pytest.approx(0.003)
    assert (by["missing_drop"], by["missing_late"], by["missing_gone"]) == (1 + d5, 2 - d5, 1)
    want = {(0, "drop"): 1 + d5, (0, "late"): 1 - d5, (2, "late"): 1, (2, "gone"): 1}
    assert p.rounds.missed == {k: n for k, n in want.items() if n}
