"""Hyper-parameters of the distributed algorithm (Algorithm 3) and of the centralized baseline.

Plain stdlib dataclasses so that coordinator_free stays numpy-only; the launcher's pydantic
config embeds them (pydantic validates stdlib dataclasses field by field and runs __post_init__).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

CONSENSUS_MODES = ("algorithm2", "gram")
GRAM_SOLVERS = ("frank_wolfe", "exact")


def _check(cond: bool, msg: str) -> None:
    if not cond:
        raise ValueError(msg)


@dataclass(frozen=True)
class AlgorithmParams:
    """Parameters shared by the distributed algorithm and the centralized baseline.

    Sample budget per policy iteration: (critic_episodes + actor_episodes) episodes of `horizon`
    joint steps, all started from s_0; the critic (Algorithm 1) learns from the critic episodes,
    run with the epsilon-exploration policy; the actor estimate (13)-(14) uses the B actor episodes,
    run with pi_theta.
    """

    kappa: int = 1
    """kappa: agent i's critic sees the states and rewards of its kappa-hop neighbourhood N_i^kappa."""
    iterations: int = 300
    """T: number of policy iterations (Algorithm 3, line 3)."""
    horizon: int = 20
    """H: steps per episode, for both the critic and the actor episodes."""
    actor_episodes: int = 10
    """B: episodes per iteration for the policy-gradient estimate (13)-(14)."""
    critic_episodes: int = 10
    """Episodes per iteration for the TD critic; K = critic_episodes * (horizon - 1) TD samples."""
    epsilon: float = 0.1
    """epsilon of the exploration policy pi^eps = (1 - eps) pi_theta + eps / |A_i| used by the critic."""
    eta_w: float = 0.2
    """eta_w: constant TD learning rate of Algorithm 1 (the same for every objective)."""
    eta_w_schedule: Literal["constant", "visit_harmonic"] = "visit_harmonic"
    """constant: eta_w at every update (the paper); visit_harmonic: per feature key max(eta_w, 1/visits),
    which averages a key's first targets instead of creeping up from w = 0 (see coordinator_free.critic)."""
    critic_warm_start: bool = True
    """Start Algorithm 1 from the previous iteration's w instead of w = 0 (the paper resets to 0)."""
    actor_baseline: Literal["none", "critic_value"] = "critic_value"
    """Baseline b_i subtracted from Q-hat in the actor estimate (14): "none" = (14) as printed (b_i = 0);
    "critic_value" = the critic's own value b_i^m(s) = sum_a pi_i(a|s_i) Qhat_i^m(s, a) (action-independent,
    so the estimate's expectation is unchanged; see coordinator_free.actor). Without it the score is weighted by
    Q-hat ~ -2 whose action differences are ~0.1, B = 10 episodes give a direction at cosine ~0.1 with the exact
    gradient, and the KL-bounded steps of that noise can walk a run below its start (docs/BENCHMARKS.md, the N = 3
    collapses). The centralized baseline uses the same rule with its global Q-hat, per agent block."""
    eta_theta: float = 20.0
    """eta_theta: policy step size of update (18), constant over t."""
    max_policy_kl: Literal["off"] | float = 0.2
    """Trust region of update (18): agent i scales its step eta_theta g_{i,t} by the largest c in (0, 1] with
    max_s KL(pi_{theta_i}(.|s) || pi_{theta_i + c eta_theta g_{i,t}}(.|s)) <= max_policy_kl (a local rule on the
    agent's own policy; the direction of each agent's block is kept). "off": the plain update (18) as
    printed. Without it one noisy early step (B = 10 episodes, the estimate's error larger than the gradient)
    moves logits by ~5 and saturates a softmax in a poor stationary point (docs/BENCHMARKS.md, "Small N against
    the exact optimum").
    The centralized baseline applies the same rule to every agent's block of its step."""
    eta_lambda: Literal["inverse_square"] | float = "inverse_square"
    """eta_lambda,t of update (17): "inverse_square" = 1/(t+1)^2 as in Theorem 2, or a constant in (0, 1]."""
    k_lambda: int = 10
    """K_lambda: Frank-Wolfe steps of Algorithm 2 (and of Gram mode with the frank_wolfe solver)."""
    consensus_rounds: int = 40
    """L: Metropolis averaging rounds per consensus run (exact agreement would need infinitely many)."""
    consensus: Literal["algorithm2", "gram"] = "algorithm2"
    """algorithm2: Algorithm 2 as written (K_lambda runs of L rounds, M values each);
    gram: one run of L rounds on the local M x M Gram matrices, then each agent solves (15) itself."""
    consensus_protocol: Literal["ratio", "metropolis"] = "ratio"
    """How an average is agreed on: ratio = robust ratio consensus with running sums (exact average under
    packet loss; the default); metropolis = plain averaging with the Metropolis weights (16), a missing
    value replaced by the last one received (biased under loss)."""
    relay_repeats: int = 2
    """Rounds per relay hop: the first carries the trajectories, later ones re-send only what the receiver
    has not acknowledged (acks ride on every relay message), so a lost trajectory gets another chance."""
    gram_solver: Literal["frank_wolfe", "exact"] = "frank_wolfe"
    """Gram mode's local solver: K_lambda Frank-Wolfe steps (same lambda-hat as Algorithm 2 under exact
    consensus) or the exact min-norm solution."""
    theta_init_std: float = 0.1
    """Standard deviation of the Gaussian initial theta_{i,1} (Algorithm 3, line 2)."""
    keep_uniform_iterate: bool = True
    """Also keep theta at the iterate T-hat drawn uniformly from 1..T (Algorithm 3, line 17)."""
    lambda_init: tuple[float, ...] | None = None
    """lambda_{i,0}, the start of update (17) for every agent (and the centralized baseline): None = uniform 1/M;
    a preference vector (M entries >= 0, summing to 1). With eta_lambda,t = 1/(t+1)^2 about half of it stays in
    lambda_t for good (prod_t (1 - eta_lambda,t) = 1/2), so it steers a run toward a trade-off (momarl front
    --steer preference)."""
    lambda_consensus: bool = True
    """Carry lambda_{i,t-1} along in this iteration's consensus runs (M more values per consensus message:
    Algorithm 2 averages (2M,) instead of (M,), Gram mode (M + 1, M) instead of (M, M)) and start update (17)
    from its consensus estimate instead of the agent's own lambda_{i,t-1}. The paper's lambda_t is one vector
    shared by all agents; distributed, a Frank-Wolfe vertex that splits (agents' estimates of y on either side of
    a near-tie: L = 40 rounds leave ~5e-3 consensus error fault-free, more under loss) would leave the agents'
    lambda_{i,t} different for good (about half of every early lambda-hat stays, prod_t (1 - eta_lambda,t) =
    1/2). Where the lambda_{i,t} agree, the estimate equals them up to rounding. False: update (17) on the
    agent's own lambda_{i,t-1}, as printed (docs/BENCHMARKS.md, "lambda_consensus")."""
    output_iterate: Literal["last", "uniform"] = "last"
    """Which iterate is the run's policy (policy.npz `theta`, final evaluation): last = theta_{T+1} after the
    last update; uniform = theta_{T-hat}, Algorithm 3's output (line 17; needs keep_uniform_iterate)."""

    def __post_init__(self) -> None:
        _check(self.kappa >= 0, f"kappa must be >= 0, got {self.kappa}")
        _check(self.iterations >= 1, f"iterations must be >= 1, got {self.iterations}")
        _check(self.horizon >= 2, f"horizon must be >= 2 (TD needs a next step), got {self.horizon}")
        _check(self.actor_episodes >= 1, f"actor_episodes must be >= 1, got {self.actor_episodes}")
        _check(self.critic_episodes >= 1, f"critic_episodes must be >= 1, got {self.critic_episodes}")
        _check(0.0 <= self.epsilon <= 1.0, f"epsilon must be in [0, 1], got {self.epsilon}")
        _check(self.eta_w > 0.0, f"eta_w must be > 0, got {self.eta_w}")
        _check(self.eta_w_schedule in ("constant", "visit_harmonic"),
               f"eta_w_schedule must be 'constant' or 'visit_harmonic', got {self.eta_w_schedule!r}")
        _check(self.eta_theta > 0.0, f"eta_theta must be > 0, got {self.eta_theta}")
        _check(self.actor_baseline in ("none", "critic_value"),
               f"actor_baseline must be 'none' or 'critic_value', got {self.actor_baseline!r}")
        if isinstance(self.max_policy_kl, str):
            _check(self.max_policy_kl == "off", f"max_policy_kl must be 'off' or > 0, got {self.max_policy_kl!r}")
        else:
            _check(float(self.max_policy_kl) > 0.0, f"max_policy_kl must be 'off' or > 0, got {self.max_policy_kl}")
        if isinstance(self.eta_lambda, str):
            _check(self.eta_lambda == "inverse_square",
                   f"eta_lambda must be 'inverse_square' or a number in (0, 1], got {self.eta_lambda!r}")
        else:
            _check(0.0 < float(self.eta_lambda) <= 1.0, f"eta_lambda must be in (0, 1], got {self.eta_lambda}")
        _check(self.k_lambda >= 1, f"k_lambda must be >= 1, got {self.k_lambda}")
        _check(self.consensus_rounds >= 0, f"consensus_rounds must be >= 0, got {self.consensus_rounds}")
        _check(self.consensus in CONSENSUS_MODES, f"consensus must be one of {CONSENSUS_MODES}, got {self.consensus!r}")
        _check(self.consensus_protocol in ("ratio", "metropolis"),
               f"consensus_protocol must be 'ratio' or 'metropolis', got {self.consensus_protocol!r}")
        _check(self.relay_repeats >= 1, f"relay_repeats must be >= 1, got {self.relay_repeats}")
        _check(self.gram_solver in GRAM_SOLVERS, f"gram_solver must be one of {GRAM_SOLVERS}, got {self.gram_solver!r}")
        _check(self.theta_init_std >= 0.0, f"theta_init_std must be >= 0, got {self.theta_init_std}")
        if self.lambda_init is not None:
            lam = tuple(float(x) for x in self.lambda_init)
            _check(len(lam) >= 1 and all(x >= 0.0 for x in lam) and abs(sum(lam) - 1.0) <= 1e-9,
                   f"lambda_init must be non-negative and sum to 1, got {self.lambda_init}")
        _check(self.output_iterate in ("last", "uniform"),
               f"output_iterate must be 'last' or 'uniform', got {self.output_iterate!r}")
        _check(self.output_iterate == "last" or self.keep_uniform_iterate,
               "output_iterate = 'uniform' needs keep_uniform_iterate = true")

    @classmethod
    def preset(cls, name: str, **overrides) -> AlgorithmParams:
        """The parameters of preset `name` (see PRESETS), with `overrides` on top (validated as usual)."""
        if name not in PRESETS:
            raise ValueError(f"preset must be one of {tuple(PRESETS)}, got {name!r}")
        return cls(**{**PRESETS[name], **overrides})

    def initial_lambda(self, m: int):
        """lambda_{i,0} as an (M,) array (uniform unless lambda_init is set)."""
        import numpy as np

        if self.lambda_init is None:
            return np.full(m, 1.0 / m)
        _check(len(self.lambda_init) == m, f"lambda_init has {len(self.lambda_init)} entries for M = {m} objectives")
        return np.asarray(self.lambda_init, dtype=np.float64)

    @property
    def episodes(self) -> int:
        """E: episodes stepped in parallel per iteration (critic episodes first, then actor episodes)."""
        return self.critic_episodes + self.actor_episodes

    def eta_lambda_at(self, t: int) -> float:
        """eta_lambda,t for iteration t >= 1."""
        if isinstance(self.eta_lambda, str):
            return 1.0 / (t + 1) ** 2
        return float(self.eta_lambda)


PRESETS: dict[str, dict] = {
    # The embedded defaults (see the fields above and README, "Choices the paper leaves open").
    "default": {},
    # The algorithm as printed where the paper is specific: constant eta_w (Algorithm 1), the critic restarted
    # from w = 0 in every iteration (Algorithm 1, line 2), plain averaging with the Metropolis weights (16) in
    # Algorithm 2, update (18) without a trust region, (14) without a baseline, Algorithm 3's output theta_{T-hat}
    # (line 17) as the policy, and update (17) on each agent's own lambda_{i,t-1}. One correction stays: the TD
    # update multiplies delta by phi at k, not at k + 1 as (11) prints (a misprint: phi_{k+1} is not the gradient
    # of the prediction phi_k^T w being corrected; see critic.py).
    # Values the paper leaves open (eta_w, eta_theta, B, H, K, L, K_lambda, epsilon) keep their defaults.
    "paper": {
        "eta_w_schedule": "constant",
        "critic_warm_start": False,
        "consensus": "algorithm2",
        "consensus_protocol": "metropolis",
        "max_policy_kl": "off",
        "actor_baseline": "none",
        "eta_lambda": "inverse_square",
        "keep_uniform_iterate": True,
        "output_iterate": "uniform",
        "lambda_consensus": False,
    },
}
"""Named parameter sets: `AlgorithmParams.preset(name)`; `preset = "paper"` in a run config."""
