"""``dcmotor gap`` wired: the diagnosis (``simulator.gap``) handed the learner's policy learner.

The simulator layer never imports the learner; the policy gap and the self-test's nfq collection
policy need one, so the application, which sits above both, passes ``learner.core.loop.learn_policy``
(imported only when a policy is learned: a refused input costs no torch import).
"""

from __future__ import annotations

from protocol.policy import QNetwork
from simulator.dynamics import Dynamics
from simulator.gap import cli


def learn_policy(dynamics: Dynamics, episodes: int, seed: int) -> QNetwork:
    """``learner.core.loop.learn_policy``, imported on first use."""
    from learner.core.loop import learn_policy as nfq_learn_policy

    return nfq_learn_policy(dynamics, episodes, seed)


def main(argv: list[str]) -> int:
    return cli.main(argv, learn_policy=learn_policy)
