"""The shared recordings obey the task contract, and bad archives fail naming file and field."""

from __future__ import annotations

import zipfile

import numpy as np
import pytest

from protocol.golfcart import DataError, load_session, load_transitions, session_files
from protocol.task import cost, is_forbidden, ramp
from tests.conftest import NO_DATA, real_data_files, valid_session_arrays

REAL_FILES = real_data_files()
per_real_file = pytest.mark.parametrize(
    "path", REAL_FILES or [pytest.param(None, marks=pytest.mark.skip(reason=NO_DATA))],
    ids=[path.name for path in REAL_FILES] or ["no-data"])


def episode_firsts(episode: np.ndarray) -> np.ndarray:
    """True on the first row of every episode within one session."""
    first = np.ones(len(episode), dtype=bool)
    first[1:] = episode[1:] != episode[:-1]
    return first


# --- the real files against protocol.task -------------------------------------------------------

@per_real_file
def test_next_voltage_is_the_ramp_of_the_previous_action(path):
    arrays = load_session(path)
    first = episode_firsts(arrays["episode"])
    previous_action = np.concatenate([[0], arrays["action"][:-1]])
    # one-step delay: the command an action sets is applied one step later; the first step keeps its voltage
    expected = np.where(first, arrays["voltage"], ramp(arrays["voltage"], previous_action))
    wrong = ~np.isclose(arrays["next_voltage"], expected, rtol=0, atol=1e-9)
    assert not wrong.any(), (f"{path.name}: {wrong.sum()} transitions break the delayed ramp, first at row "
                             f"{np.argmax(wrong)}")
    # and the delay is real: ramping with the action of the same row would not fit
    undelayed = np.where(first, arrays["voltage"], ramp(arrays["voltage"], arrays["action"]))
    assert (~np.isclose(arrays["next_voltage"], undelayed, rtol=0, atol=1e-9)).any()


@per_real_file
def test_recorded_cost_is_the_task_cost_exactly(path):
    arrays = load_session(path)
    expected = cost(arrays["next_pos"], arrays["next_vel"], arrays["next_voltage"])
    wrong = expected != arrays["cost"]
    assert not wrong.any(), f"{path.name}: {wrong.sum()} rows differ, first at row {np.argmax(wrong)}"


@per_real_file
def test_failed_is_the_forbidden_set(path):
    arrays = load_session(path)
    np.testing.assert_array_equal(arrays["failed"], is_forbidden(arrays["next_pos"], arrays["next_vel"]),
                                  err_msg=path.name)


@per_real_file
def test_episodes_are_contiguous_and_chain(path):
    arrays = load_session(path)
    first = episode_firsts(arrays["episode"])
    # steps count from 0 and rise by one within an episode
    assert (arrays["step"][first] == 0).all()
    assert (np.diff(arrays["step"])[~first[1:]] == 1).all()
    # the state a transition lands in is the next transition's state, within an episode
    inner = ~first[1:]
    for now, then in (("next_pos", "pos"), ("next_vel", "vel"), ("next_voltage", "voltage")):
        np.testing.assert_allclose(arrays[now][:-1][inner], arrays[then][1:][inner], atol=1e-12, err_msg=f"{path.name}: {now}")
    # an episode ends at the latest where it failed
    failed_then_more = arrays["failed"][:-1] & inner
    assert not failed_then_more.any()


def test_load_transitions_concatenates_every_file(data_dir, real_transitions):
    per_file = [load_session(path) for path in REAL_FILES]
    assert len(real_transitions) == sum(len(arrays["pos"]) for arrays in per_file)
    assert real_transitions.sources == tuple(str(path) for path in REAL_FILES)
    np.testing.assert_array_equal(np.bincount(real_transitions.session), [len(a["pos"]) for a in per_file])
    assert real_transitions.states.shape == (len(real_transitions), 3)
    np.testing.assert_array_equal(real_transitions.next_states[:, 1], real_transitions.next_vel)
    starts = real_transitions.episode_starts()
    assert (real_transitions.step[starts] == 0).all()
    assert len(starts) == sum(episode_firsts(a["episode"]).sum() for a in per_file)


def test_subset_and_select(data_dir):
    two = load_transitions(REAL_FILES[:2])
    assert len(two.sources) == 2
    chosen = two.select(two.action == 1)
    assert len(chosen) == int((two.action == 1).sum()) and (chosen.action == 1).all()
    assert chosen.sources == two.sources


# --- bad input --------------------------------------------------------------------------------

def test_synthetic_session_is_valid(write_session):
    # the fixture the bad-input tests mutate must itself load, or they would prove nothing
    path = write_session()
    assert len(load_transitions(path)) == len(valid_session_arrays()["pos"])


def test_missing_file_names_the_path(tmp_path):
    missing = tmp_path / "absent.npz"
    with pytest.raises(DataError, match="absent.npz"):
        load_transitions(missing)
    with pytest.raises(DataError, match="absent.npz"):
        load_session(missing)


def test_empty_directory_is_refused(tmp_path):
    with pytest.raises(DataError, match="no .npz"):
        session_files(tmp_path)


def test_non_zip_file_is_refused(tmp_path):
    path = tmp_path / "garbage.npz"
    path.write_bytes(b"this is not a zip archive\n" * 10)
    with pytest.raises(DataError, match="garbage.npz.*not an .npz archive"):
        load_transitions(path)


def test_truncated_zip_is_refused(write_session):
    path = write_session("cut.npz")
    path.write_bytes(path.read_bytes()[:200])
    with pytest.raises(DataError, match="cut.npz"):
        load_transitions(path)


def test_missing_array_is_named(write_session):
    path = write_session("no_vel.npz", drop=("next_vel",))
    with pytest.raises(DataError, match="no_vel.npz.*next_vel"):
        load_transitions(path)


def test_two_dimensional_field_is_refused(write_session):
    path = write_session("flat.npz", pos=np.zeros((6, 2)))
    with pytest.raises(DataError, match="flat.npz.*'pos'.*one-dimensional"):
        load_transitions(path)


def test_mismatched_lengths_are_refused(write_session):
    path = write_session("short.npz", vel=np.zeros(5))
    with pytest.raises(DataError, match="short.npz.*differ in length"):
        load_transitions(path)


def test_object_array_needs_pickle_and_is_refused(write_session):
    path = write_session("objects.npz", cost=np.array([0.001] * 12, dtype=object))
    with pytest.raises(DataError, match="objects.npz.*'cost'.*pickle"):
        load_transitions(path)


def test_wrong_dtype_is_refused(write_session):
    path = write_session("strings.npz", pos=np.array(["a"] * 12))
    with pytest.raises(DataError, match="strings.npz.*'pos'.*dtype"):
        load_transitions(path)


@pytest.mark.parametrize("bad_value", [2, -1])
def test_action_outside_zero_one_is_refused(write_session, bad_value):
    actions = (np.arange(12) % 2).astype(np.int8)
    actions[7] = bad_value
    path = write_session("actions.npz", action=actions)
    with pytest.raises(DataError, match=f"actions.npz.*'action'.*row 7 holds {bad_value}"):
        load_transitions(path)


@pytest.mark.parametrize("field", ["pos", "next_vel", "cost"])
@pytest.mark.parametrize("bad", [np.nan, np.inf])
def test_non_finite_values_are_refused(write_session, field, bad):
    values = valid_session_arrays()[field].copy()
    values[3] = bad
    path = write_session("nan.npz", **{field: values})
    with pytest.raises(DataError, match=f"nan.npz.*'{field}'.*non-finite"):
        load_transitions(path)


def test_empty_session_is_refused(write_session):
    empty = {name: value[:0] for name, value in valid_session_arrays().items()}
    path = write_session("empty.npz", **empty)
    with pytest.raises(DataError, match="empty.npz.*no transitions"):
        load_transitions(path)


def test_one_bad_file_among_good_ones_is_named(write_session):
    good = write_session("good.npz")
    bad = write_session("bad.npz", drop=("failed",))
    with pytest.raises(DataError, match="bad.npz.*failed"):
        load_transitions([good, bad])


def test_files_are_only_read(write_session):
    path = write_session()
    before = path.read_bytes()
    load_transitions(path)
    assert path.read_bytes() == before
    assert zipfile.is_zipfile(path)
