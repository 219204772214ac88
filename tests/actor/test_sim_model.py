"""A sim actor that runs the learner's model of the cart (``--sim model``): it starts on the shipped
plant, switches to each newer model the learner publishes, and refuses one it cannot run."""

from __future__ import annotations

import time

import pytest

from protocol import wire
from simulator.plant import load_params
from tests.system import Processes, Watcher, free_endpoint, loopback_session


def model(version: int, **motor) -> bytes:
    document = load_params().to_dict()
    document["motor"].update(motor)
    return wire.encode(wire.Model("learner-test", version, {k: document[k] for k in ("format", "motor", "effects")},
                                  {"rollout_10": 0.02}, 500))


@pytest.mark.slow
def test_a_sim_actor_runs_each_newer_model_of_the_cart_and_refuses_one_it_cannot_run(tmp_path):
    endpoint, run = free_endpoint(), "simmodel"
    publisher = loopback_session(listen=[endpoint])
    watcher = Watcher(run, endpoint)
    processes = Processes(tmp_path / "logs")
    try:
        processes.start("sim", "sim-actor", "--run", run, "--connect", endpoint, "--id", "sim-m-0", "--sim", "model",
                        "--pace", "free", "--nice", "0", "--state-dir", str(tmp_path / "sim"))
        watcher.wait(lambda w: "sim-m-0" in w.status, 60, "the sim actor's heartbeat")
        assert watcher.get("sim-m-0", "model_version") == 0  # the shipped plant until a model comes
        key = watcher.keys.model
        publisher.put(key, model(3, speed_per_volt=3.0))
        watcher.wait(lambda w: w.get("sim-m-0", "model_version") == 3, 30, "model 3 in use")
        publisher.put(key, model(2, speed_per_volt=9.0))  # older: ignored
        publisher.put(key, model(5, time_constant_s=-1.0))  # not a plant: refused, model 3 stays
        watcher.wait(lambda w: w.get("sim-m-0", "models_refused") == 1, 30, "model 5 refused")
        time.sleep(1.5)
        watcher.poll()
        assert watcher.get("sim-m-0", "model_version") == 3
        assert watcher.get("sim-m-0", "model_rollout_10") == pytest.approx(0.02)
        assert "rows" in watcher.status["sim-m-0"] and watcher.get("sim-m-0", "rows") > 0
    finally:
        processes.stop_all()
        watcher.close()
        publisher.close()
