"""Upper bounds on the sizes of a run's messages, from its sizes alone (no I/O): the receive limit of
protocol.make_context and the transport choice of runconfig (Zenoh's low-latency transport does not fragment)."""

from __future__ import annotations

from momarl.coordinator_free.graph import khop

RECEIVE_MARGIN = 2  # a receiver's size limit is this many times the bound: an honest message is never near it


def message_bound(params, spec, n_traj: int) -> int:
    """An upper bound on the size of any message of a run that carries at most n_traj trajectories (a relay
    message; the others are far smaller): every state as 4 bytes, every reward as 8, generous envelope slack."""
    e, h, m = params.episodes, params.horizon, spec.n_objectives
    traj = e * h * 4 + params.critic_episodes * h * m * 8 + 128
    return n_traj * traj + e * (8 + 8 * m) + (m * m * 8) + 4096


def array_bound(n_traj: int) -> int:
    """The most arrays (msgpack ext values) a receiver takes in one message of a run whose messages carry at most
    n_traj trajectories: a relay message has two per trajectory (states, rewards), every other message at most two
    (an observation's states and rewards); RECEIVE_MARGIN times that. A message of many tiny arrays costs its
    receiver microseconds per array to decode (milliseconds for one of the default run's 48 kB): it is refused at
    the first array past the bound."""
    return RECEIVE_MARGIN * (2 * n_traj + 2)


def largest_message_bound(params, spec, graph) -> int:
    """message_bound of the largest message any process of the run sends: an agent relays at most the
    trajectories of its kappa-hop neighbourhood."""
    return message_bound(params, spec, max(len(khop(graph, i, params.kappa)) for i in range(spec.n_agents)))


def transport_limit(params, spec, graph, max_message_bytes: int | None = None) -> int:
    """The largest message a process's Zenoh session takes in (transport.link.rx.max_message_size): the run's
    max_message_bytes, else RECEIVE_MARGIN x largest_message_bound."""
    return max_message_bytes or RECEIVE_MARGIN * largest_message_bound(params, spec, graph)
