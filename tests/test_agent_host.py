"""The agent host and the env-server host without processes: on in-memory Links (runtime.links.MemoryNetwork).

- A whole run of N agent hosts and the env-server host, each on its own thread, gives the theta of the in-process
  engine bit for bit (fault-free, and under drops and delays in the lockstep slot model).
- The parts on their own, on a ManualClock (virtual time, nothing sleeps): the round scheduler's deadlines, the
  env client's failures, the receive path's validation, a restarted agent's rejoin.
"""

from __future__ import annotations

import json
import logging
import threading

import numpy as np
import pytest
from conftest import SMALL

from momarl.agent_node.agent_host import AgentHost, EnvClient, Rejoin, RoundScheduler
from momarl.agent_node.checkpoint import Persister, load_checkpoint
from momarl.agent_node.runtime import protocol as P
from momarl.agent_node.runtime import wire
from momarl.agent_node.runtime.config import load_config
from momarl.agent_node.runtime.faults import FaultModel
from momarl.agent_node.runtime.links import (
    Endpoint,
    LivelinessChange,
    ManualClock,
    MemoryNetwork,
    Message,
    VirtualClock,
)
from momarl.agent_node.runtime.netmodels import Deadlines
from momarl.agent_node.runtime.process_frame import Counters, ProcessFailure
from momarl.agent_node.runtime.receive import Peers, Receiver
from momarl.agent_node.runtime.runconfig import RunFile, default_network
from momarl.agent_node.runtime.rundir import JsonlWriter, atomic_write, read_jsonl
from momarl.coordinator_free.agent import EnvRequest, NeighbourRequest
from momarl.coordinator_free.graph import build_graph
from momarl.coordinator_free.params import AlgorithmParams
from momarl.coordinator_free.schedule import MessageSchedule
from momarl.env_server.factory import build_env, env_spec_of
from momarl.env_server.process import EnvServerHost
from momarl.launch.engine import DistributedEngine

LOG = logging.getLogger("test")

# The shape of a consensus value with the default parameters ((2M,): y and lambda_{t-1}, lambda_consensus)
V = MessageSchedule.of(AlgorithmParams(), 2, 2).consensus_shape(3)


def _run_file(cfg, deadlines=None) -> RunFile:
    net = default_network(cfg.env.n_agents, run_id="mem",
                          deadlines=deadlines or Deadlines(startup_timeout_s=20, round_schedule="lockstep"))
    return RunFile(cfg, net, env_spec_of(build_env(cfg.env)))


def run_in_memory(cfg, run_dir, deadlines=None, log_for=lambda name: LOG, timeout: float = 120,
                  prepare=lambda hosts: None, clock: VirtualClock | None = None) -> np.ndarray:
    """The env-server host and every agent host on one MemoryNetwork, a thread each; returns theta.
    log_for(name): the logger of host "env" or "agent<i>"; prepare(hosts) runs before they start; clock: run the
    hosts in virtual time (VirtualClock.run: in turns, nothing sleeps) instead of the real clock."""
    rf = _run_file(cfg, deadlines)
    net = MemoryNetwork(clock)
    graph = build_graph(cfg.env.graph, cfg.env.n_agents)
    rid = rf.net.run_id
    hosts = [EnvServerHost(rf, run_dir, log_for("env"), net.endpoint(P.env_endpoint(rid, cfg.env.n_agents)))]
    hosts += [AgentHost(rf, i, run_dir, log_for(f"agent{i}"),
                        net.endpoint(P.agent_endpoint(rid, i, graph.neighbours(i)))) for i in range(cfg.env.n_agents)]
    prepare(hosts)
    errors: list[BaseException] = []

    def run(h):
        try:
            h.run()
        except BaseException as e:  # noqa: BLE001 - reported by the test
            errors.append(e)
        finally:
            h.links.close()

    if clock is not None:
        clock.run([lambda h=h: run(h) for h in hosts], timeout)
    else:
        threads = [threading.Thread(target=run, args=(h,), daemon=True) for h in hosts]
        for th in threads:
            th.start()
        for th in threads:
            th.join(timeout=timeout)
        assert not any(th.is_alive() for th in threads), "a host did not finish"
    assert not errors, errors
    return np.stack([h.agent.theta for h in hosts[1:]])


def _engine_theta(cfg) -> np.ndarray:
    eng = DistributedEngine(build_env(cfg.env), cfg.params, cfg.seed, cfg.faults)
    for t in range(1, cfg.params.iterations + 1):
        eng.run_iteration(t)
    return eng.theta()


@pytest.mark.parametrize("over", [
    {"env": {"n_agents": 4}, "params": {**SMALL, "iterations": 3}},
    {"env": {"n_agents": 5}, "params": {**SMALL, "iterations": 2, "kappa": 2, "consensus": "gram"}, "seed": 3},
])
def test_hosts_on_memory_links_equal_the_in_process_engine(over, tmp_path):
    cfg = load_config(None, {**over, "out": tmp_path, "progress": False})
    theta = run_in_memory(cfg, tmp_path)
    assert np.array_equal(theta, _engine_theta(cfg))


def test_a_scheduled_crash_falls_where_the_schedule_says_however_fast_the_run(tmp_path):
    """faults.crashes: each process dies at its crash point itself (here `die` records instead of killing): the env
    server at the start of iteration 2 with its checkpoint before 2 and the line of 1 on disk, agent 1 early in
    iteration 3 with its line of 2 on disk; once each, in a run far faster than any launcher's poll."""
    from momarl.agent_node.runtime.rundir import RunDir
    from momarl.env_server.checkpoint import load_env_checkpoint
    cfg = load_config(None, {"env": {"n_agents": 3}, "params": {**SMALL, "iterations": 4}, "out": tmp_path,
                             "progress": False, "faults": {"crashes": [
                                 {"process": "env_server", "at_iteration": 2}, {"agent": 1, "at_iteration": 3}]}})
    files, seen = RunDir(tmp_path), []

    def prepare(hosts):
        env, agent1 = hosts[0], hosts[2]
        env.die = lambda what: seen.append(("env", [r["t"] for r in read_jsonl(files.env_metrics)],
                                            load_env_checkpoint(files.env_checkpoint, "mem")["next_t"]))
        agent1.die = lambda what: seen.append(("agent1", [r["t"] for r in read_jsonl(files.agent_report(1))]))
        assert hosts[1].crash_at == hosts[3].crash_at == frozenset()

    theta = run_in_memory(cfg, tmp_path, prepare=prepare)
    assert sorted(seen) == [("agent1", [1, 2]), ("env", [1], 2)]
    assert np.array_equal(theta, _engine_theta(cfg))  # nothing else changed


def test_adaptive_hosts_under_drops_complete_and_agree(tmp_path):
    """The adaptive schedule under 30 % drops: not bit-identical to the engine, but the run completes, messages
    were lost (and some absorbed late or missed), and every agent ends with the same lambda-hat."""
    cfg = load_config(None, {"env": {"n_agents": 4}, "params": {**SMALL, "iterations": 3, "consensus_rounds": 30},
                             "out": tmp_path, "progress": False,
                             "faults": {"seed": 4, "links": {"drop": 0.3}}})
    theta = run_in_memory(cfg, tmp_path, Deadlines(startup_timeout_s=20, round_schedule="adaptive"))
    assert np.isfinite(theta).all()
    reports = [json.loads(ln) for i in range(4) for ln in (tmp_path / "agents" / f"agent_{i}.jsonl").read_text()
               .splitlines()]
    assert sorted(r["t"] for r in reports) == [1, 1, 1, 1, 2, 2, 2, 2, 3, 3, 3, 3]
    assert sum(r["missing_messages"] for r in reports) > 0
    last = [r for r in reports if r["t"] == 3]
    lam_hat = np.array([r["lambda_hat"] for r in last])
    assert np.abs(lam_hat - lam_hat.mean(axis=0)).max() < 1e-2


def test_hosts_under_faults_equal_the_engine_in_the_slot_model(tmp_path):
    """Drops and delays below the round deadline: the lockstep slots give the engine's exchange exactly."""
    cfg = load_config(None, {"env": {"n_agents": 4}, "params": {**SMALL, "iterations": 2}, "out": tmp_path,
                             "progress": False,
                             "faults": {"seed": 2, "round_timeout_ms": 60, "links": {"drop": 0.3, "delay_ms": 2,
                                                                                       "jitter_ms": 8}}})
    theta = run_in_memory(cfg, tmp_path)
    assert np.array_equal(theta, _engine_theta(cfg))
    reports = [json.loads(ln) for i in range(4) for ln in (tmp_path / "agents" / f"agent_{i}.jsonl").read_text()
               .splitlines()]
    assert sum(r["missing_messages"] for r in reports) > 0  # the drops happened: "equal" is not the fault-free run
    # the receivers' "drop" reasons are the senders' fault-model decisions, iteration by iteration and link by link
    # (a pure function of the fault seed: independent of timing, unlike "late")
    tallies = [json.loads(ln) for i in range(4) for ln in (tmp_path / "agents" / f"faults_{i}.jsonl").read_text()
               .splitlines()]
    for t in (1, 2):
        mine = [r for r in reports if r["t"] == t]
        assert all(sum(r["missing_by_reason"].values()) == r["missing_messages"] and r["missing_by_reason"]["gone"]
                   == 0 for r in mine)
        received = sorted((j, r["agent"], n) for r in mine for j, why, n in r["missing_from"] if why == "drop")
        sent = sorted((a, b, n) for f in tallies if f["t"] == t for a, b, n in f["dropped"] + f["partitioned"])
        assert received == sent


# ----------------------------------------------------------------------------- the parts, in virtual time
class Part:
    """Agent 1 of a 3-agent line (neighbours 0 and 2) on a ManualClock; `peer` publishes what 0, 2 and the env
    server would."""

    def __init__(self, faults=None, dl=None, params=None):
        self.cfg = load_config(None, {"env": {"n_agents": 3, "graph": "line"},
                                      "params": {**SMALL, "iterations": 5, **(params or {})},
                                      **({"faults": faults} if faults else {})})
        self.spec = env_spec_of(build_env(self.cfg.env))
        self.graph = build_graph("line", 3)
        self.clock = ManualClock()
        net = MemoryNetwork(self.clock)
        self.links = net.endpoint(P.agent_endpoint("r", 1, (0, 2)))
        self.peer = net.endpoint(Endpoint(subscribe=("momarl/r/**",), publish=("momarl/r/**",)))
        self.peers = Peers("r")
        self.counters = Counters()
        self.receiver = Receiver(self.links, self.peers, self.counters, LOG, {})
        self.ctx = P.make_context(self.cfg, self.spec, "r", 1, None, self.graph)
        self.dl = dl or Deadlines(round_schedule="lockstep")
        fm = FaultModel(self.cfg.faults, 3, self.graph.edges) if self.cfg.faults.active else None
        self.rounds = RoundScheduler(self.links, self.receiver, self.peers, "r", 1, (0, 2), self.ctx, self.dl,
                                     self.counters, lambda: fm)
        self.env = EnvClient(self.links, self.receiver, self.peers, "r", 1, self.ctx, self.dl, self.counters)
        for who in (None, 0, 2):
            self.peer.declare_token(P.live_key("r", "alive", who))
        self.receiver.drain()

    def nb(self, src, t, phase, rnd, body, at, sent=None, lag=0.0):
        """Neighbour src's message, sent now or at virtual time `sent` (its `ts`), arriving at virtual time `at`; lag:
        how long its sender's previous round waited for messages that did not come."""
        data = P.encode_nb("r", src, 1, t, phase, rnd, body, lag, ts=self.clock.now() if sent is None else sent)
        self.clock.call_at(at, self.peer.send, P.link_key("r", src, 1), data)


class _FloodLinks:
    """Links whose peer never stops sending garbage: every recv returns a message at once, 1 us later."""

    def __init__(self, limit: int = 100_000):
        self.clock, self.calls, self.limit = ManualClock(), 0, limit

    def recv(self, deadline: float) -> Message:
        self.calls += 1
        if self.calls > self.limit:
            raise AssertionError("the wait went on long after its deadline")
        self.clock.advance_to(self.clock.now() + 1e-6)
        return Message("momarl/r/link/0/1/nb", b"\xc1garbage")


def test_a_flood_does_not_keep_a_wait_open_past_its_deadline():
    """Every wait ends: after its deadline a wait handles at most PAST_DEADLINE_ITEMS more items, however fast a
    peer sends (a 1 ms wait under a flood of one message per us: about 1000 before it, that many after)."""
    from momarl.agent_node.runtime.receive import PAST_DEADLINE_ITEMS

    links = _FloodLinks()
    counters = Counters()
    rec = Receiver(links, Peers("r"), counters, LOG, {})
    assert not rec.wait_until(lambda: False, links.clock.now() + 1e-3)
    assert 1000 <= links.calls <= 1000 + PAST_DEADLINE_ITEMS + 2
    assert counters.c["rejected.key"] == links.calls  # every one was handled (and rejected), none skipped
    before = links.calls
    rec.drain()  # everything there: under a flood, a bounded number
    assert links.calls - before <= PAST_DEADLINE_ITEMS + 1
    before = links.calls
    assert not rec.wait_until(lambda: False, links.clock.now() + 1e-3)  # a new wait has its own allowance
    assert links.calls - before >= 1000



def test_a_flood_slower_than_the_oversleep_window_does_not_restart_a_watched_wait():
    """pump_watched starts a deadline's window again when the process slept through it (SIGSTOP); time spent
    handling a flood is no sleep: at 1 ms per garbage message, PAST_DEADLINE_ITEMS of them past the deadline take
    8 s, far beyond OVERSLEPT_S, and the wait must still end (the env server's collect, an agent's env reply)."""
    from momarl.agent_node.runtime.receive import PAST_DEADLINE_ITEMS

    class SlowFlood(_FloodLinks):
        def recv(self, deadline):
            item = super().recv(deadline)
            self.clock.advance_to(self.clock.now() + 1e-3)
            return item

    links = SlowFlood()
    rec = Receiver(links, Peers("r"), Counters(), LOG, {})
    deadline = links.clock.now() + 0.01
    while (deadline := rec.pump_watched(deadline, 0.01)) is not None:
        pass
    assert links.calls <= 12 + PAST_DEADLINE_ITEMS


def test_round_scheduler_fault_free_waits_for_both_then_returns_at_once():
    p = Part()
    y = {"sy": np.ones(V), "sz": 1.0}
    p.nb(0, 1, "alg2", 0, y, at=0.5)
    p.nb(2, 1, "alg2", 0, None, at=1.5)  # "nothing for you": still a message, the round completes with it
    got = p.rounds.round(NeighbourRequest(1, "alg2", 0, {0: y, 2: y}))
    assert set(got) == {0} and p.clock.now() == pytest.approx(1.5)
    assert p.counters.c["round_deadline_misses"] == 0 and p.counters.c["messages_sent"] == 2


def test_round_scheduler_fault_free_deadline_and_a_late_copy_is_stale():
    p = Part(dl=Deadlines(round_schedule="lockstep", neighbour_round_timeout_s=2.0))
    y = {"sy": np.ones(V), "sz": 1.0}
    p.nb(0, 1, "alg2", 0, y, at=0.1)
    p.nb(2, 1, "alg2", 0, y, at=3.0)  # after the deadline
    got = p.rounds.round(NeighbourRequest(1, "alg2", 0, {0: y, 2: y}))
    assert set(got) == {0} and p.clock.now() == pytest.approx(2.0)
    assert p.counters.c["round_deadline_misses"] == 1 and p.counters.c["missing_messages"] == 1
    p.clock.advance_to(3.5)
    p.receiver.drain()
    assert p.counters.c["stale"] == 1


def test_round_scheduler_slots_with_faults():
    """Lockstep slots: round k closes at slot_base + (k + 1) * round_timeout; a neighbour that is not taking part
    is not waited for."""
    p = Part(faults={"round_timeout_ms": 100, "links": {"delay_ms": 1}})
    y = {"sy": np.ones(V), "sz": 1.0}
    p.rounds.begin_iteration()
    p.rounds.slot_base = 0.0
    p.nb(0, 1, "alg2", 0, y, at=0.02)
    got = p.rounds.round(NeighbourRequest(1, "alg2", 0, {0: y, 2: y}))  # 2 never sends: slot 0 ends at 0.1
    assert set(got) == {0} and p.clock.now() == pytest.approx(0.1)
    p.nb(0, 1, "alg2", 1, y, at=0.12)
    p.nb(2, 1, "alg2", 1, y, at=0.19)
    got = p.rounds.round(NeighbourRequest(1, "alg2", 1, {0: y, 2: y}))
    assert set(got) == {0, 2} and p.clock.now() == pytest.approx(0.19)
    p.peers.update(LivelinessChange(P.live_key("r", "alive", 2), False))  # agent 2 died
    p.nb(0, 1, "alg2", 2, y, at=0.21)
    got = p.rounds.round(NeighbourRequest(1, "alg2", 2, {0: y, 2: y}))
    assert set(got) == {0} and p.clock.now() == pytest.approx(0.21)  # not waited for


def test_env_client_reply_and_failures():
    p = Part(dl=Deadlines(env_step_timeout_s=1.0, env_reply_timeout_s=3.0))
    e = p.cfg.params.episodes
    data = P.encode_obs("r", 1, 1, 0, np.zeros(e, int), np.zeros((e, 3)), p.spec.n_local_states)
    p.clock.call_at(0.4, p.peer.send, P.obs_key("r", 1), data)
    resp = p.env.request(EnvRequest(1, 0, np.zeros(e, int)), first=False)
    assert resp.states.shape == (e,) and resp.rewards.shape == (e, 3) and p.clock.now() == pytest.approx(0.4)
    with pytest.raises(ProcessFailure, match="no env server reply"):
        p.env.request(EnvRequest(1, 1, np.zeros(e, int)), first=False)
    assert p.clock.now() == pytest.approx(0.4 + 3.0)
    p.peers.update(LivelinessChange(P.live_key("r", "alive"), False))
    with pytest.raises(ProcessFailure, match="env server left"):
        p.env.request(EnvRequest(1, 2, np.zeros(e, int)), first=False)


def test_env_client_does_not_blame_the_env_server_for_a_deadline_it_slept_through():
    """SIGSTOPped after sending (virtual time jumps from 0.1 to 10): the reply already on its way arrives just after
    the process resumes, and is taken; a deadline missed while the process was not running proves no silence."""
    p = Part(dl=Deadlines(env_step_timeout_s=1.0, env_reply_timeout_s=3.0))
    e = p.cfg.params.episodes
    data = P.encode_obs("r", 1, 1, 0, np.zeros(e, int), np.zeros((e, 3)), p.spec.n_local_states)

    def stopped_until(t):
        p.clock.t = t

    p.clock.call_at(0.1, stopped_until, 10.0)
    p.clock.call_at(10.05, p.peer.send, P.obs_key("r", 1), data)
    resp = p.env.request(EnvRequest(1, 0, np.zeros(e, int)), first=False)
    assert resp.states.shape == (e,) and p.clock.now() == pytest.approx(10.05)
    # awake and watching, the window is the usual one
    with pytest.raises(ProcessFailure, match="no env server reply .* within 3.0 s"):
        p.env.request(EnvRequest(1, 1, np.zeros(e, int)), first=False)
    assert p.clock.now() == pytest.approx(10.05 + 3.0)


def test_env_server_takes_the_actions_that_came_while_it_was_stopped(tmp_path):
    """The env server is SIGSTOPped (virtual time jumps from 0.2 to 5) after agent 0's action came and before the
    others' were taken: its step deadline (1 s) passed while it was not running, so it takes the actions that
    arrive right after it resumes instead of replacing them with the default action."""
    cfg = load_config(None, {"env": {"n_agents": 3, "graph": "line"}, "params": {**SMALL, "iterations": 5}})
    clock = ManualClock()
    net = MemoryNetwork(clock)
    rf = _run_file(cfg, Deadlines(env_step_timeout_s=1.0, round_schedule="lockstep"))
    rid = rf.net.run_id
    host = EnvServerHost(rf, tmp_path, LOG, net.endpoint(P.env_endpoint(rid, 3)))
    agents = net.endpoint(Endpoint(subscribe=(f"momarl/{rid}/**",), publish=(f"momarl/{rid}/**",)))
    for i in range(3):
        agents.declare_token(P.live_key(rid, "alive", i))
    host.receiver.drain()
    host.ready_written, host.part = True, {0, 1, 2}
    e = cfg.params.episodes

    def act(i):
        return P.act_key(rid, i), P.encode_act(rid, i, 2, 0, np.full(e, 1 + i), host.ctx.n_actions)

    def stopped_until(t):
        clock.t = t

    clock.call_at(0.1, agents.send, *act(0))
    clock.call_at(0.2, stopped_until, 5.0)
    for i in (1, 2):
        clock.call_at(5.05, agents.send, *act(i))
    slot = host._collect(2, 0)
    assert {i: list(a) for i, a in slot.items()} == {i: [1 + i] * e for i in range(3)}
    assert host.counters.c["missing_actions"] == 0 and clock.now() == pytest.approx(5.05)


def test_receive_path_rejects_and_counts():
    p = Part()
    y = {"sy": np.ones(V), "sz": 1.0}
    bad = [
        (P.link_key("r", 0, 1), b"\xc1 not msgpack"),  # not msgpack
        (P.link_key("r", 0, 1), P.encode_nb("r", 2, 1, 1, "alg2", 0, y)),  # envelope src 2 on 0's link
        (P.link_key("r", 0, 1), P.encode_nb("other-run", 0, 1, 1, "alg2", 0, y)),  # another run
        (P.link_key("r", 0, 1), P.encode_nb("r", 0, 1, 99, "alg2", 0, y)),  # t out of range
    ]
    for key, data in bad:
        p.receiver.handle(Message(key, data))
    rejected = {k: v for k, v in p.counters.c.items() if k.startswith("rejected.")}
    assert rejected == {"rejected.not_msgpack": 1, "rejected.sender": 1, "rejected.run_id": 1, "rejected.range": 1}
    assert p.rounds.nb_buf.size == 0
    p.receiver.handle(Message(P.link_key("r", 0, 1), P.encode_nb("r", 0, 1, 1, "alg2", 0, y)))
    assert p.rounds.nb_buf.size == 1


def test_the_fast_receive_path_takes_what_decode_takes_and_leaves_the_rest_to_it(monkeypatch):
    """A consensus message in its sender's fixed layout is read by decode's fast way (protocol._layout_nb, the key
    naming the sender) and buffered, counted as received once; anything else on a link key goes decode's general way
    and gets its rejection reason. The same messages with the layout reader refusing everything end the same."""
    y = {"sy": np.arange(float(np.prod(V))).reshape(V), "sz": 0.5}
    msgs = [P.encode_nb("r", 0, 1, 1, "alg2", 0, y), P.encode_nb("r", 2, 1, 1, "alg2", 0, None),
            P.encode_nb("r", 0, 1, 1, "alg2", 0, y),  # a second copy: a duplicate
            P.encode_nb("r", 0, 1, 99, "alg2", 1, y),  # t out of range: the layout refuses, the schema names it
            P.encode_nb("r", 0, 1, 1, "relay", 0, None),  # not the layout: taken by the general path
            P.encode_nb("r", 2, 1, 1, "alg2", 3, {**y, "sz": float("nan")})]
    keys = [P.link_key("r", src, 1) for src in (0, 2, 0, 0, 0, 2)]

    def run(fast: bool):
        p = Part()
        took, general = [], []
        layout = P._layout_nb
        monkeypatch.setitem(P._LAYOUTS, "nb", lambda d, c, s: (
            None if not fast or (m := layout(d, c, s)) is None else m) or general.append(d))
        monkeypatch.setattr(p.rounds, "_accept", lambda *a, f=p.rounds._accept: (took.append(a[1]), f(*a))[1])
        for key, data in zip(keys, msgs, strict=True):
            p.peer.send(key, data)
        p.receiver.drain()
        buf = {pos: {j: wire.pack(b) for j, b in slot.items()} for pos, slot in p.rounds.nb_buf.slots.items()}
        return p.counters.c, took, buf, general

    fast_c, fast_took, fast_buf, fast_general = run(True)
    slow_c, slow_took, slow_buf, slow_general = run(False)
    assert fast_buf == slow_buf and fast_took == slow_took == [(1, 1, 0), (1, 1, 0), (1, 1, 0), (1, 0, 0)]
    assert fast_general == msgs[3:] and slow_general == msgs  # the three in the layout: not the general way
    assert fast_c == slow_c
    assert fast_c["received"] == 6 and fast_c["duplicate"] == 1
    assert fast_c["rejected.range"] == 1 and fast_c["rejected.schema"] == 1


def test_the_env_servers_fast_path_takes_what_decode_takes_and_leaves_the_rest_to_it(tmp_path, monkeypatch):
    """The env server: an act message in encode_act's layout is read by decode's fast way (protocol._layout_act, the
    key naming the sender) and buffered; anything else on an act key goes decode's general way and gets its rejection
    reason. The same messages with the layout reader refusing everything end the same."""
    cfg = load_config(None, {"env": {"n_agents": 3, "graph": "line"}, "params": {**SMALL, "iterations": 300}})
    e = cfg.params.episodes
    rid = "mem"
    n_actions = env_spec_of(build_env(cfg.env)).n_local_actions

    def act(src, t, h, a, key_src=None):
        return P.act_key(rid, src if key_src is None else key_src), P.encode_act(rid, src, t, h, a, n_actions)

    ok = np.arange(e) % n_actions
    msgs = [act(0, 2, 0, ok), act(1, 2, -1, None), act(2, 200, 3, ok), act(0, 299, 1, ok),  # t of 1, 2 bytes
            act(0, 2, 0, ok),  # a second copy: a duplicate
            act(1, 301, 0, ok),  # t out of range: the layout refuses, the schema names it
            act(1, 2, 0, np.full(e, n_actions)),  # an action outside the local actions
            act(2, 2, 0, ok[:-1]),  # one action short
            act(2, 2, -1, ok),  # actions with the s_0 request
            act(0, 3, 0, ok, key_src=1),  # agent 0's message on agent 1's key
            (P.act_key(rid, 2), wire.pack({"v": 2, "kind": "act", "run": rid, "src": 2, "h": 1, "t": 4,
                                           "a": ok.astype(np.uint8)}))]  # valid, keys in another order

    def run(fast: bool):
        net = MemoryNetwork(ManualClock())
        host = EnvServerHost(_run_file(cfg), tmp_path, LOG, net.endpoint(P.env_endpoint(rid, 3)))
        peer = net.endpoint(Endpoint(subscribe=("none",), publish=(f"momarl/{rid}/**",)))
        general = []
        layout = P._layout_act
        monkeypatch.setitem(P._LAYOUTS, "act", lambda d, c, s: (
            None if not fast or (m := layout(d, c, s)) is None else m) or general.append(d))
        for key, data in msgs:
            peer.send(key, data)
        host.receiver.drain()
        buf = {pos: {i: (None if a is None else a.tolist()) for i, a in slot.items()}
               for pos, slot in host.acts.slots.items()}
        return host.counters.c, buf, general

    fast_c, fast_buf, fast_general = run(True)
    slow_c, slow_buf, slow_general = run(False)
    assert fast_buf == slow_buf == {(2, 0): {0: ok.tolist()}, (2, -1): {1: None}, (200, 3): {2: ok.tolist()},
                                    (299, 1): {0: ok.tolist()}, (4, 1): {2: ok.tolist()}}
    assert fast_general == [d for _, d in msgs[5:]] and slow_general == [d for _, d in msgs]
    assert fast_c == slow_c
    assert fast_c["received"] == len(msgs) and fast_c["duplicate"] == 1
    assert fast_c["rejected.range"] == 1 and fast_c["rejected.schema"] == 3 and fast_c["rejected.sender"] == 1


def test_agent_host_refuses_an_agent_id_outside_the_run(tmp_path):
    cfg = load_config(None, {"env": {"n_agents": 3}, "params": SMALL})
    with pytest.raises(ProcessFailure, match="outside"):
        AgentHost(_run_file(cfg), 3, tmp_path, LOG, MemoryNetwork().endpoint(P.agent_endpoint("mem", 3, ())))


# ----------------------------------------------------------------------------- Rejoin, in virtual time
class Restarted:
    """Agent 1 of a 3-agent line restarted from its checkpoint of iteration `c` (the state after c, a report line
    that the kill lost), on a ManualClock; `peer` plays the env server and the neighbours."""

    def __init__(self, tmp_path, c=2, iterations=10, startup_s=20.0):
        self.cfg = load_config(None, {"env": {"n_agents": 3, "graph": "line"},
                                      "params": {**SMALL, "iterations": iterations}})
        self.clock = ManualClock()
        net = MemoryNetwork(self.clock)
        self.peer = net.endpoint(Endpoint(subscribe=("momarl/mem/**",), publish=("momarl/mem/**",),
                                          liveliness=P.liveliness_sub_key("mem")))
        links = net.endpoint(P.agent_endpoint("mem", 1, (0, 2)))
        self.host = AgentHost(_run_file(self.cfg, Deadlines(startup_timeout_s=startup_s)), 1, tmp_path, LOG, links)
        h = self.host
        atomic_write(h.ckpt_path, h._checkpoint_bytes(c, {"t": c, "agent": 1}, None))
        self.ck = load_checkpoint(h.ckpt_path, "mem", 1)
        h.persister = Persister()
        self.reports = JsonlWriter(h.files.agent_report(1))
        self.rejoin = Rejoin(h, self.reports, JsonlWriter(h.files.agent_faults(1)))

    def obs(self, t, at):
        e = self.cfg.params.episodes
        data = P.encode_obs("mem", 1, t, 0, np.zeros(e, int), np.zeros((e, 3)), self.host.spec.n_local_states)
        self.clock.call_at(at, self.peer.send, P.obs_key("mem", 1), data)

    def lines(self):
        self.host.persister.close()
        return read_jsonl(self.reports.path)

    def tokens_seen(self):
        out = []
        while (item := self.peer.recv(self.clock.now())) is not None:
            if isinstance(item, LivelinessChange) and item.present:
                out.append(item.key)
        return out


def test_rejoin_sits_out_and_takes_part_from_the_next_but_one_iteration(tmp_path):
    r = Restarted(tmp_path, c=2)
    for who in (None, 0, 2):
        r.peer.declare_token(P.live_key("mem", "alive", who))
    r.obs(5, at=0.5)  # the env server's messages say the run is at iteration 5
    assert r.rejoin.run(r.ck) == 7
    h = r.host
    assert (h.restored_from, h.rejoined_at, h.skipped) == (2, 7, [3, 4, 5, 6])
    assert h.agent.completed_iterations == 6 and r.clock.now() == pytest.approx(0.5)
    assert P.live_key("mem", "alive", 1, 7) in r.tokens_seen()
    lines = r.lines()  # the report line of 2 the kill lost, re-added, then the iterations sat out
    assert [(x["t"], x.get("skipped", False)) for x in lines] == [(2, False)] + [(t, True) for t in range(3, 7)]


def test_rejoin_after_the_run_is_over_takes_part_in_nothing(tmp_path):
    r = Restarted(tmp_path, c=2, iterations=5)
    r.host.files.env_summary.write_text("{}")  # the env server has stepped its last iteration
    assert r.rejoin.run(r.ck) is None
    assert r.host.skipped == [3, 4, 5] and r.clock.now() == 0.0


def test_rejoin_with_a_restarted_env_server_redoes_from_its_iteration(tmp_path):
    """Every process restarted (launch --resume): the env server's token names restart 1 and iteration 3; the
    checkpoint holds the state after 2, so the agent takes part from 3 like a first process."""
    r = Restarted(tmp_path, c=2)
    r.peer.declare_token(P.live_key("mem", "alive", None, 3, 1))
    for who in (0, 2):
        r.peer.declare_token(P.live_key("mem", "alive", who))
    assert r.rejoin.run(r.ck) == 3
    h = r.host
    assert (h.restored_from, h.env_k, h.skipped, h.rejoined_at) == (2, 1, [], None) and 3 in h.first_requests
    assert {P.live_key("mem", "alive", 1), P.live_key("mem", "ready", 1)} <= set(r.tokens_seen())


def test_rejoin_without_an_env_server_fails_after_the_startup_window(tmp_path):
    r = Restarted(tmp_path, c=2, startup_s=20.0)
    with pytest.raises(ProcessFailure, match="no env server within 20.0 s"):
        r.rejoin.run(r.ck)
    assert r.clock.now() == pytest.approx(40.0)  # the wait for a restarted env server, then the startup window
    r.lines()


def test_a_replaced_consensus_result_is_counted_and_logged_once(tmp_path, monkeypatch, caplog):
    """The state machine's count of consensus results it replaced (coordinator_free.agent._sane) reaches the
    agent's counters (its summary) with one warning. SANE_LIMIT = 0 makes every result count as absurd."""
    import momarl.coordinator_free.agent as core

    monkeypatch.setattr(core, "SANE_LIMIT", 0.0)
    cfg = load_config(None, {"env": {"n_agents": 3}, "params": {**SMALL, "iterations": 2}, "out": tmp_path,
                             "progress": False})
    with caplog.at_level(logging.WARNING):
        run_in_memory(cfg, tmp_path)
    for i in range(3):
        counters = json.loads((tmp_path / "agents" / f"agent_{i}.summary.json").read_text())["counters"]
        assert counters["insane_consensus"] >= 2, counters  # at least once per iteration (lambda-hat)
    assert sum("a consensus result was absurd" in r.getMessage() for r in caplog.records) == 3  # once per agent
