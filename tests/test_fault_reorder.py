"""Message reordering, the fault kind added through the fault-kind table (agent_node.runtime.faults.LINK_KINDS /
TALLY_KINDS) and the fate function alone: its flag, tally, history and both engines follow from them."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import SMALL, LaunchedRun

from momarl.agent_node.runtime.config import load_config
from momarl.agent_node.runtime.faults import FaultConfig, FaultModel, changed_faults
from momarl.agent_node.runtime.links import Endpoint, FaultyLinks, ManualClock, MemoryNetwork, Route
from momarl.agent_node.runtime.rundir import read_jsonl
from momarl.launch.cli import build_parser
from momarl.launch.flags import fault_flags
from momarl.launch.run import train

A = Endpoint(subscribe=("t/b/**",), publish=("t/a/x",), liveliness="t/live/**")
B = Endpoint(subscribe=("t/a/**",), publish=("t/b/x",), liveliness="t/live/**")


def test_reorder_holds_back_by_half_the_deadline_and_leaves_the_other_decisions_alone():
    base = {"seed": 4, "round_timeout_ms": 120,
            "links": {"drop": 0.2, "delay_ms": 3, "jitter_ms": 10, "duplicate": 0.3}}
    plain = FaultModel(FaultConfig.model_validate(base), 2, [(0, 1)])
    held = FaultModel(FaultConfig.model_validate({**base, "links": {**base["links"], "reorder": 0.4}}), 2, [(0, 1)])
    n_held = 0
    for rnd in range(400):
        a, b = plain.fate(0, 1, 1, "alg2", rnd), held.fate(0, 1, 1, "alg2", rnd)
        assert len(a) == len(b)  # drops and duplicates: the same decisions
        shift = {round(y - x, 12) for x, y in zip(a, b, strict=True)}
        assert shift <= {0.0, 0.06}  # every copy held by 120 ms / 2, or none
        n_held += shift == {0.06}
    tally = held.take_tally()
    assert 100 < n_held < 230 and tally.total("reordered") == n_held
    assert plain.take_tally().total("reordered") == 0
    assert tally.total("dropped") > 0 and tally.total("duplicated") > 0


def test_a_held_message_is_overtaken_on_the_links():
    """FaultyLinks (manual clock): a held message of round r arrives after round r + 1's."""
    cfg = FaultConfig.model_validate({"seed": 1, "round_timeout_ms": 100, "links": {"reorder": 0.5}})
    clock = ManualClock()
    net = MemoryNetwork(clock)
    model, reference = FaultModel(cfg, 2, [(0, 1)]), FaultModel(cfg, 2, [(0, 1)])
    a, b = FaultyLinks(net.endpoint(A), lambda: model), net.endpoint(B)
    order = []
    for rnd in range(40):
        a.send("t/a/x", rnd.to_bytes(2, "big"), Route(0, 1, 1, "alg2", rnd))
        while (item := b.recv(clock.now() + 0.005)) is not None:
            order.append(int.from_bytes(item.data, "big"))
    while (item := b.recv(clock.now() + 1.0)) is not None:
        order.append(int.from_bytes(item.data, "big"))
    assert sorted(order) == list(range(40))  # nothing lost
    assert order != sorted(order)  # overtaken
    held = [r for r in range(40) if reference.fate(0, 1, 1, "alg2", r)[0] > 0]
    assert held and all(order.index(r) > order.index(r + 1) for r in held if r + 1 < 40 and r + 1 not in held)


def test_the_reorder_flag_comes_from_the_table():
    assert "--reorder" in [f.names[0] for f in fault_flags()]
    args = build_parser().parse_args(["fault", "run", "--reorder", "0.25"])
    assert args.cfg__faults__links__reorder == 0.25
    assert changed_faults(FaultConfig(), reorder=0.25).links.reorder == 0.25
    assert FaultConfig.model_validate({"links": {"reorder": 0.25}}).active
    with pytest.raises(ValueError):
        FaultConfig.model_validate({"links": {"reorder": 1.5}})


@pytest.mark.zenoh
@pytest.mark.timeout(180)
def test_launch_equals_train_under_reordering_and_duplicates(tmp_path):
    """Held-back (overtaken) and duplicated copies within the round deadline: the same theta, metrics and fault
    history in both engines (the round buffer keeps a message of a later round, a second copy is a counted
    duplicate). Nothing is dropped, so every round waits for every message (a link the fault model cannot drop
    waits up to the crash bound): no copy can miss its round on a loaded machine."""
    faults = {"seed": 7, "round_timeout_ms": 60, "links": {"delay_ms": 1, "jitter_ms": 4, "duplicate": 0.2,
                                                           "reorder": 0.3}}
    params = {**SMALL, "actor_episodes": 2, "critic_episodes": 2, "iterations": 2}
    out = tmp_path / "runs"
    (tmp_path / "r.toml").write_text("[params]\n" + "".join(f"{k} = {v!r}\n" for k, v in params.items()))
    (tmp_path / "f.toml").write_text(
        "seed = 7\nround_timeout_ms = 60.0\n[links]\n" + "".join(f"{k} = {v}\n" for k, v in faults["links"].items()))
    args = ["--config", str(tmp_path / "r.toml"), "--fault-schedule", str(tmp_path / "f.toml"), "--agents", "4",
            "--out", str(out), "--run-name", "zen", "--no-progress", "--eval-episodes", "5", "--startup-timeout", "60",
            "--seed", "3", "--round-schedule", "lockstep"]
    cfg = load_config(tmp_path / "r.toml", {"env": {"n_agents": 4}, "seed": 3, "out": out, "run_name": "inproc",
                                            "progress": False,
                                            "faults": FaultConfig.model_validate(faults).model_dump()})
    train(cfg, eval_episodes=5, log=lambda *a: None)
    with LaunchedRun(args, out / "zen") as run:
        rc = run.wait(timeout=150)
        assert rc == 0, run.output()
    a, b = out / "inproc", out / "zen"
    assert np.array_equal(np.load(a / "policy.npz")["theta"], np.load(b / "policy.npz")["theta"])
    assert read_jsonl(a / "faults.jsonl") == read_jsonl(b / "faults.jsonl")
    tallies = [r for r in read_jsonl(a / "faults.jsonl") if "event" not in r]
    assert all(sum(n for _, _, n in r[k]) > 0 for r in tallies for k in ("reordered", "duplicated"))
    assert not any(r["late"] for r in tallies)  # every held copy made its round
    for ra, rb in zip(read_jsonl(a / "metrics.jsonl"), read_jsonl(b / "metrics.jsonl"), strict=True):
        for k in ra:
            if k not in ("wall_time", "bytes_per_agent"):
                assert ra[k] == pytest.approx(rb[k], abs=1e-12), (ra["t"], k)
