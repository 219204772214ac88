"""The courier's episode accounting alone: episodes read off the rows, each ended one published once."""

from __future__ import annotations

import numpy as np
import zenoh

from actor.courier.episodes import EpisodeBook
from actor.courier.publisher import Publisher, PutFailures
from protocol import wire
from protocol.keys import RunKeys
from tests.actor.courier_parts import RUN, decoded, ring_rows, settle
from tests.system import received

KEYS = RunKeys(RUN)


def test_episodes_are_followed_across_batches_and_published_when_they_end(sessions):
    actor_session, learner = sessions
    subscriber = learner.declare_subscriber(KEYS.episodes("sim-p-0"), zenoh.handlers.FifoChannel(64))
    book = EpisodeBook("sim-p-0", 100, Publisher(actor_session, KEYS.episodes("sim-p-0"), "sim-p-0", PutFailures()))
    settle()
    on_goal = ring_rows(250, episode=0, end=wire.END_CODES["time_limit"], goal=True, policy_version=4)
    book.follow(on_goal[:100], first_seq=0)                  # one episode over two batches
    assert set(book.open) == {0} and book.episodes == 0
    book.follow(on_goal[100:], first_seq=100)
    off_goal = ring_rows(250, episode=1, end=wire.END_CODES["time_limit"])
    forbidden = ring_rows(12, episode=2, end=wire.END_CODES["forbidden"])
    book.follow(np.concatenate([off_goal, forbidden, ring_rows(5, episode=3)]), first_seq=250)
    assert set(book.open) == {3}
    assert book.figures() == {"episodes": 3, "successes": 1}
    messages = decoded(received(subscriber, 3), "episode")
    assert [(m.episode, m.steps, m.success, m.end, m.first_seq) for m in messages] == [
        (100, 250, True, "time_limit", 0), (101, 250, False, "time_limit", 250), (102, 12, False, "forbidden", 500)]
    first = messages[0]
    assert first.policy_version == 4 and abs(first.cost - 2.5) < 1e-9 and abs(first.start_actual - 0.3) < 1e-6
    assert [(episode, success) for episode, success, _ in book.take_log()] == [(100, 1.0), (101, 0.0), (102, 0.0)]
    assert book.take_log() == []


def test_episodes_the_loop_aborted_end_as_aborted_and_are_not_counted(sessions):
    actor_session, learner = sessions
    subscriber = learner.declare_subscriber(KEYS.episodes("cart-0"), zenoh.handlers.FifoChannel(64))
    book = EpisodeBook("cart-0", 0, Publisher(actor_session, KEYS.episodes("cart-0"), "cart-0", PutFailures()))
    settle()
    book.follow(np.concatenate([ring_rows(30, episode=0), ring_rows(3, episode=1)]), first_seq=0)
    book.close_aborted(1)                        # the device was lost in episode 0; episode 1 goes on
    assert set(book.open) == {1}
    book.close_aborted(1)                        # seen already: nothing more
    (message,) = decoded(received(subscriber, 1), "episode")
    assert (message.episode, message.end, message.steps, message.success) == (0, "aborted", 30, False)
    assert book.figures() == {"episodes": 0, "successes": 0} and len(book.take_log()) == 1
