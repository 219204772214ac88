"""``dcmotor actor`` and ``dcmotor sim-actor`` as commands: flags made from the settings they set (each
default written once, in the dataclass), and ``--count`` starting one real process per actor id."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from actor.commands import hardware, sim
from actor.commands.running import courier_launch
from actor.courier import CourierSettings
from actor.loop import LoopSettings
from protocol.commandline import settings_from

ROOT = Path(__file__).resolve().parents[2]


def test_the_sim_actor_s_flags_default_to_its_settings():
    args = sim.build_parser().parse_args([])
    assert (args.sim, args.count, args.wheels, sim.chosen_niceness(args)) == ("physics", 1, 1, sim.SIM_NICENESS)
    assert sim.chosen_niceness(sim.build_parser().parse_args(["--count", "8"])) == sim.sims_niceness(8) == 9
    assert sim.chosen_niceness(sim.build_parser().parse_args(["--count", "8", "--nice", "1"])) == 1
    assert settings_from(args, LoopSettings, LoopSettings(block_when_full=True)) == LoopSettings(
        pace="snapshot", episodes_per_snapshot=1, block_when_full=True)
    launch = courier_launch(args, "sim-c-0", "physics", "snapshot")
    assert launch.settings.drain_seconds == CourierSettings().drain_seconds == 3.0
    assert (launch.settings.min_batch_rows, launch.settings.max_unacked_rows, launch.settings.tick_s) == (1024, 200_000, 0.01)
    free = courier_launch(sim.build_parser().parse_args(["--pace", "free"]), "sim-c-0", "physics", "free")
    assert (free.settings.min_batch_rows, free.settings.tick_s) == (1024, 0.05)  # it ticks slower, it gathers anyway
    given = sim.build_parser().parse_args(["--pace", "realtime", "--episodes-per-snapshot", "3", "--drain-seconds", "0.5",
                                           "--connect", "tcp/127.0.0.1:9"])
    assert settings_from(given, LoopSettings, LoopSettings()) == LoopSettings(pace="realtime", episodes_per_snapshot=3)
    launch = courier_launch(given, "sim-c-0", "physics", "realtime")
    assert (launch.settings.min_batch_rows, launch.settings.tick_s) == (1, 0.01)
    assert launch.settings.drain_seconds == 0.5 and launch.network.connect == ("tcp/127.0.0.1:9",)


def test_the_hardware_actor_s_flags(tmp_path):
    args = hardware.build_parser().parse_args(["--port", "/dev/x", "--state-dir", str(tmp_path)])
    assert (args.id, args.priority, args.drain_seconds) == ("cart-0", 50, None)   # None: the dataclass's default
    launch = courier_launch(args, args.id, "cart", "free")  # the cart's courier is the cart's, whatever the pace
    assert launch.identity.state_dir == tmp_path and launch.settings == CourierSettings()
    help_text = hardware.build_parser().format_help()
    assert "(default 3.0)" in " ".join(help_text.split())


@pytest.mark.slow
def test_count_starts_one_sim_actor_process_per_id(tmp_path):
    env = {**os.environ, "XDG_STATE_HOME": str(tmp_path)}
    result = subprocess.run([sys.executable, "-m", "deploy.cli", "sim-actor", "--count", "2", "--id", "sim-c", "--run",
                             "count", "--seconds", "3", "--drain-seconds", "0.2", "--pace", "free", "--nice", "0",
                             "--connect", "tcp/127.0.0.1:9"], env=env, cwd=ROOT, capture_output=True, text=True,
                            timeout=120)
    assert result.returncode == 0, result.stderr[-3000:]
    for actor in ("sim-c-0", "sim-c-1"):
        journal = tmp_path / "dcmotor-rl" / "count" / actor / "journal"
        assert any(journal.glob("journal-*.log")), f"{actor} kept no journal"
    assert "sim-c-0: 1 wheel(s) in physics plant" in result.stderr and "sim-c-1:" in result.stderr


def test_a_killed_actors_ring_is_removed_by_the_next_actor_and_a_live_ones_kept(tmp_path):
    # SIGKILL leaves an actor no chance to unlink its 9 MB ring in /dev/shm (the suite left 30)
    from actor.commands.running import remove_stale_rings

    gone = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True,
                          check=True, timeout=60)
    dead = tmp_path / f"dcmotor-run-cart-0-{gone.stdout.strip()}.ring"
    live = tmp_path / f"dcmotor-run-cart-1-{os.getpid()}.ring"
    other = tmp_path / "dcmotor-notes.ring"
    for path in (dead, live, other):
        path.write_bytes(b"ring")
    assert remove_stale_rings(tmp_path) == [dead]
    assert not dead.exists() and live.exists() and other.exists()


def test_more_than_two_sims_each_yield_so_that_together_they_weigh_as_two():
    # the kernel's CPU weight falls 1.25x per niceness step: 8 sims at 3 left the fit 6 % of its CPU
    from actor.commands.sim import SIM_NICENESS, sims_niceness

    assert sims_niceness(1) == sims_niceness(2) == SIM_NICENESS
    for count in range(2, 40):
        together = count * 1.25 ** -(sims_niceness(count) - SIM_NICENESS)
        assert 2 / 1.12 <= together <= 2 * 1.12, (count, sims_niceness(count), together)
    assert sims_niceness(10_000) == 19
    with pytest.raises(ValueError, match="0 sims"):
        sims_niceness(0)


def test_dcmotor_up_gives_its_sims_the_niceness_of_their_count(tmp_path):
    from actor.commands.sim import sims_niceness
    from actor.partition import Partition
    from deploy.up import build_parser, plan_children

    for count in (2, 8):
        args = build_parser().parse_args(["--sims", str(count)])
        planned = plan_children(args, "up-x", tmp_path, "tcp/127.0.0.1:1", "physics", Partition("off", who="test"))
        sims = [c.command for c in planned if c.name.startswith("sims:")]
        assert len(sims) == count
        assert all(command[command.index("--nice") + 1] == str(sims_niceness(count)) for command in sims), count
