"""Reading a learner's stored rows (``simulator.run_data``): the cart's episodes come back as the
golf-cart Recording they were, simulated rows are only counted, and bad datasets are named."""

from __future__ import annotations

import numpy as np
import pytest

from learner.service.store import DatasetStore
from protocol import wire
from protocol.golfcart import Recording
from protocol.recordlog import RecordLog
from simulator.gap.collect import CollectSettings, collect
from simulator.plant import load_params
from simulator.run_data import (
    NoRowsError,
    RunDataError,
    SchemaVersionError,
    TornTailError,
    dataset_path,
    read_run,
)

_CART: list = []


def cart_recording() -> Recording:
    if not _CART:
        _CART.append(collect(load_params(), "pd", CollectSettings(episodes=6, seed=2)))
    return _CART[0]


def batches(recording: Recording, actor: str, source: str, simulator: str, size: int = 300) -> list[wire.Transitions]:
    """The rows of one session of ``recording`` as an actor sends them (state: pos, vel, voltage, pending)."""
    n = len(recording)
    state = np.column_stack([recording.pos, recording.vel, recording.voltage, recording.next_voltage])
    following = np.r_[recording.next_voltage[1:], 0.0]
    next_state = np.column_stack([recording.next_pos, recording.next_vel, recording.next_voltage, following])
    arrays = {"episode": recording.episode.astype("<i8"), "step": recording.step.astype("<i4"),
              "t_monotonic": np.arange(n) * 0.02, "t_wall": 1.7e9 + np.arange(n) * 0.02, "state": state,
              "action": recording.action.astype("u1"), "command": recording.next_voltage, "cost": recording.cost,
              "next_state": next_state, "end": np.where(recording.failed, 1, 0).astype("u1"),
              "policy_version": np.zeros(n, dtype="<i8"), "period_ms": np.full(n, 20.0, dtype="<f4")}
    return [wire.Transitions(actor, source, simulator, first, {k: v[first:first + size] for k, v in arrays.items()})
            for first in range(0, n, size)]


def store(folder, *groups: list[wire.Transitions]) -> None:
    """Through the learner's own store, as ``dcmotor learner`` writes its dataset."""
    dataset = DatasetStore(folder)
    for group in groups:
        for batch in group:
            dataset.add(batch, wire.encode(batch))
    dataset.close()


def one_session(recording: Recording, index: int) -> Recording:
    return recording.select(recording.session == index)


@pytest.fixture
def run_folder(tmp_path):
    recording = cart_recording()
    sim = collect(load_params(), "random", CollectSettings(episodes=4, seed=3))
    store(tmp_path / "run" / "learner", batches(one_session(recording, 0), "cart-0", "real", "cart"),
          batches(sim, "sim-up-0", "sim", "physics"))
    return tmp_path / "run"


def test_the_carts_rows_come_back_as_the_recording_they_were(run_folder):
    data = read_run(run_folder)
    expected = one_session(cart_recording(), 0)
    got = data.recording
    assert data.actors == ("cart-0",) and data.cart_rows == len(expected) and data.dropped_rows == 0
    for name in ("pos", "vel", "voltage", "action", "next_pos", "next_vel", "next_voltage", "failed", "step"):
        np.testing.assert_array_equal(getattr(got, name), getattr(expected, name), err_msg=name)
    assert data.episodes == len(expected.episode_starts())
    assert data.sim_rows == {"physics": len(collect(load_params(), "random", CollectSettings(episodes=4, seed=3)))}
    assert got.sources == ("run/cart-0",)


def test_a_run_folder_a_learner_folder_and_the_file_name_the_same_dataset(run_folder):
    file = run_folder / "learner" / "dataset.log"
    assert dataset_path(run_folder) == dataset_path(run_folder / "learner") == dataset_path(file) == file


def test_a_folder_without_stored_rows_is_named(tmp_path):
    (tmp_path / "empty").mkdir()
    with pytest.raises(NoRowsError, match="empty: holds no stored rows"):
        read_run(tmp_path / "empty")
    with pytest.raises(NoRowsError, match="no such run folder"):
        read_run(tmp_path / "absent")
    RecordLog(tmp_path / "fresh" / "dataset.log").close()
    with pytest.raises(NoRowsError, match="an empty dataset"):
        read_run(tmp_path / "fresh")


def test_a_dataset_of_simulated_rows_only_says_so(tmp_path):
    sim = collect(load_params(), "random", CollectSettings(episodes=2, seed=3))
    store(tmp_path / "sims", batches(sim, "sim-a-0", "sim", "knn"))
    with pytest.raises(NoRowsError, match=r"no rows of a cart actor.*from knn"):
        read_run(tmp_path / "sims")


def test_a_dataset_of_another_schema_version_is_named(tmp_path):
    batch = batches(one_session(cart_recording(), 0), "cart-0", "real", "cart")[0]
    payload = bytearray(wire.encode(batch))
    key = payload.find(b"\xa6schema")  # the map's "schema" key; its value, 1, follows as one byte
    assert payload[key + 7] == wire.SCHEMA
    payload[key + 7] = wire.SCHEMA + 1
    log = RecordLog(tmp_path / "old" / "dataset.log")
    log.append(bytes(payload))
    log.close()
    with pytest.raises(SchemaVersionError, match=f"schema version {wire.SCHEMA + 1}, this build reads {wire.SCHEMA}"):
        read_run(tmp_path / "old")


def test_a_torn_tail_is_named_and_not_read_past(run_folder):
    file = run_folder / "learner" / "dataset.log"
    whole = file.stat().st_size
    with open(file, "ab") as handle:
        handle.write(b"\x40\x00\x00\x00\x00\x00")  # a header promising 64 bytes, none written
    with pytest.raises(TornTailError, match=f"torn tail: 6 byte.*at byte {whole}"):
        read_run(run_folder)
    assert file.stat().st_size == whole + 6  # read-only: nothing cut, nothing written


def test_a_file_that_is_no_record_log_is_named(tmp_path):
    (tmp_path / "dataset.log").write_bytes(b"not a log")
    with pytest.raises(RunDataError, match="not a learner's dataset"):
        read_run(tmp_path)


def test_an_episode_is_cut_at_a_missing_step_and_the_rest_counted(tmp_path):
    session = one_session(cart_recording(), 0)
    keep = ~((session.episode == 1) & (session.step == 30))
    store(tmp_path / "gap", batches(session.select(keep), "cart-0", "real", "cart"))
    data = read_run(tmp_path / "gap")
    second = data.recording.select(data.recording.episode == 1)
    assert second.step.max() == 29
    assert data.dropped_rows == int(np.sum(session.episode == 1)) - 31
