"""The recordings a diagnosis judges by: loading ``--real``, refusing what cannot support it, splitting it.

Every figure of improvement is measured on a held-out part the fits never see. The split is by
session and by episode: every third session (in name order, starting with the third) is held out
whole, since sessions differ more than episodes within one (the wheel's day, its warmth, its
tyres); of the other sessions every ``episode_every``-th episode is held out too, so that every
session shows up in the held-out part and the gap can be reported per session. The long episodes
(more than ``HORIZON`` steps: the only ones the held-out starts come from) are dealt apart from the
short ones, counted across those sessions (the second, sixth, tenth, ...), so that the held-out
part gets its share of them whatever the short ones do: a recording of mostly short episodes,
dealt as one sequence, can leave a single long episode held out, and an interval over one episode
is no interval. Sessions a given parameter file was identified on are never held out.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np

from protocol.golfcart import DataError, Recording, load_transitions, session_files


HORIZON = 50
"""Steps ahead the held-out open-loop predictions are judged at (the longest of 10, 25, 50)."""


class GapError(ValueError):
    """Input a diagnosis cannot work from; the message names the file or option (exit status 2)."""


@dataclass(frozen=True)
class SplitSettings:
    """How ``--real`` is divided into a fitting part and a held-out part."""

    session_every: int = 3
    """With at least this many sessions, every this-many-th session is held out whole."""
    episode_every: int = 4
    """Of the sessions that are not held out whole, every this-many-th episode is held out."""
    min_episodes: int = 4
    """Fewer episodes than this cannot be split into a part to fit and a part to judge."""


@dataclass(frozen=True)
class Split:
    fit: Recording
    held: Recording
    held_sessions: tuple[str, ...]
    """Sessions held out whole (file names)."""
    description: str


def load_real(files: Sequence[str | os.PathLike], option: str = "--real") -> Recording:
    """The transitions of ``files``; anything that is not one consistent golf-cart recording is a GapError."""
    if not files:
        raise GapError(f"{option}: no files given")
    try:
        paths = session_files(list(files))
    except DataError as error:
        raise GapError(f"{option}: {error}") from error
    suffixes = {path.suffix for path in paths}
    if suffixes != {".npz"}:
        odd = next(path for path in paths if path.suffix != ".npz")
        raise GapError(f"{option}: {odd} is not a golf-cart .npz archive; files of different formats cannot be "
                       f"mixed (convert it to the golf-cart format first)")
    try:
        transitions = load_transitions(paths)
    except DataError as error:
        raise GapError(f"{option}: {error}") from error
    _check_one_encoder(transitions, option)
    starts = transitions.episode_starts()
    if len(starts) < 2:
        raise GapError(f"{option}: {', '.join(str(p) for p in paths)} hold(s) one episode only; a diagnosis needs "
                       f"episodes to fit on and others to judge on (at least {SplitSettings.min_episodes})")
    return transitions


def _check_one_encoder(transitions: Recording, option: str, counts_per_rev: int = 11208) -> None:
    """Files whose positions are whole encoder counts cannot be mixed with files whose are not."""
    whole = []
    for index, source in enumerate(transitions.sources):
        pos = transitions.pos[transitions.session == index] * counts_per_rev
        whole.append(bool(np.all(np.abs(pos - np.round(pos)) < 1e-6)))
    if len(set(whole)) > 1:
        counted = transitions.sources[whole.index(True)]
        other = transitions.sources[whole.index(False)]
        raise GapError(f"{option}: mixed formats: {other} holds positions that are not whole encoder counts "
                       f"(1/{counts_per_rev} rev) while {counted} does; record both the same way")


def split(transitions: Recording, settings: SplitSettings = SplitSettings(),
          keep_in_fit: Iterable[str] = ()) -> Split:
    """Fitting and held-out parts (see the module docstring); ``keep_in_fit`` names sessions never held out."""
    names = [Path(source).name for source in transitions.sources]
    keep = set(keep_in_fit)
    order = sorted(range(len(names)), key=lambda i: names[i])
    candidates = [i for i in order if names[i] not in keep]
    whole = set()
    if len(names) >= settings.session_every:
        whole = set(candidates[settings.session_every - 1::settings.session_every])
    first = transitions.episode_starts()
    lengths = np.diff(np.r_[first, len(transitions)])
    session = transitions.session[first]
    kept = np.isin(session, [i for i in range(len(names)) if names[i] in keep])
    long = lengths > HORIZON
    rank = np.zeros(len(first), dtype=int)  # a short episode's rank within its session
    for index in range(len(names)):
        short = (session == index) & ~long
        rank[short] = np.arange(np.sum(short))
    dealt = long & ~kept & ~np.isin(session, list(whole))  # long episodes: ranked across the sessions dealt
    rank[dealt] = np.arange(np.sum(dealt))
    # every episode_every-th: the last of each run of them for the short, the second for the long, so that a
    # recording with only two long episodes still holds one out
    phase = np.where(dealt, min(1, settings.episode_every - 1), settings.episode_every - 1)
    held_episode = np.isin(session, list(whole)) | (rank % settings.episode_every == phase)
    held_episode &= ~kept
    if len(first) < settings.min_episodes or held_episode.all() or not held_episode.any():
        raise GapError(f"--real: {len(first)} episode(s) cannot be split into a fitting and a held-out part "
                       f"(need at least {settings.min_episodes}, some of them outside the sessions a parameter "
                       f"file was identified on)")
    rows = np.repeat(held_episode, lengths)
    held_names = tuple(names[i] for i in sorted(whole))
    description = (f"held out: sessions {', '.join(held_names) or 'none'} whole, and every "
                   f"{settings.episode_every}th episode of the others; {int(held_episode.sum())} of "
                   f"{len(first)} episodes, {int((held_episode & long).sum())} of the {int(long.sum())} of "
                   f"{HORIZON + 1}+ steps")
    return Split(transitions.select(~rows), transitions.select(rows), held_names, description)


def episodes_of(transitions: Recording) -> int:
    return len(transitions.episode_starts())


def transitions_from_arrays(arrays: dict[str, np.ndarray], source: str) -> Recording:
    """A Recording from per-row arrays in the golf-cart format (a synthetic 'real' recording)."""
    columns = {name: np.asarray(arrays[name]) for name in ("pos", "vel", "voltage", "action", "cost", "next_pos",
                                                            "next_vel", "next_voltage", "failed", "episode", "step")}
    session = np.asarray(arrays.get("session", np.zeros(len(columns["pos"]), dtype=np.int16)))
    sources = tuple(f"{source}#{i}" for i in range(int(session.max()) + 1))
    return Recording(**columns, session=session, sources=sources)


MIN_RUN_EPISODES = 8
"""A run's cart rows must hold this many episodes of 51+ steps: a fitting part and a held-out part
(every fourth episode) each long enough to judge 50-step predictions on."""


def is_run(paths: Sequence[str | os.PathLike]) -> bool:
    """Whether ``--real`` names a learner's stored rows (a run folder, a state folder, a dataset.log)."""
    if len(paths) != 1:
        return False
    path = Path(paths[0])
    if path.is_dir():
        return (path / "learner" / "dataset.log").is_file() or (path / "dataset.log").is_file() or \
            not any(path.glob("*.npz"))
    return path.suffix == ".log"


def load_run(path: str | os.PathLike, option: str = "--real") -> tuple[Recording, dict]:
    """The cart's rows a learner stored (``simulator.run_data``) and what the run held besides; a run
    with too few rows to decide, or a bad dataset, is a GapError with one line naming it."""
    from simulator.run_data import RunDataError, read_run

    try:
        data = read_run(path)
    except RunDataError as error:
        raise GapError(f"{option}: {error}") from error
    recording = data.recording
    first = recording.episode_starts()
    lengths = np.diff(np.r_[first, len(recording)])
    long_episodes = int(np.sum(lengths > HORIZON))
    if long_episodes < MIN_RUN_EPISODES:
        raise GapError(f"{option}: {data.path}: too few rows to decide: the cart's rows hold {len(first)} episode(s) "
                       f"({len(recording):,} transitions), {long_episodes} of them of 51+ steps; a diagnosis needs at "
                       f"least {MIN_RUN_EPISODES} such episodes (about {MIN_RUN_EPISODES * 6} s of the cart's time "
                       f"in episodes): let the run go on longer (dcmotor up --minutes 10) and ask again")
    info = {"dataset": str(data.path), "cart_actors": list(data.actors), "cart_rows": data.cart_rows,
            "episodes": len(first), "dropped_rows": data.dropped_rows, "sim_rows": data.sim_rows}
    return recording, info


def sims_model(info: dict) -> tuple[str, str]:
    """The ``--sim`` spec of the model the run's sim actors used (the most rows), and a sentence saying so."""
    from protocol.golfcart import DEFAULT_DATA_DIR
    from simulator.plant import DEFAULT_PARAMS_FILE

    sims = info.get("sim_rows") or {}
    if not sims:
        return f"physics:{DEFAULT_PARAMS_FILE}", ("the run had no sim actors; judged against the shipped physics "
                                                  "plant, the model sim actors use by default")
    used = max(sims, key=sims.get)
    if used == "knn":
        files = [str(p) for p in sorted(Path(DEFAULT_DATA_DIR).glob("*.npz"))]
        if not files:
            raise GapError(f"--real: the run's sim actors used the 1-NN simulator over {DEFAULT_DATA_DIR}, which is "
                           f"not here; name a simulator with --sim")
        return "knn:" + ",".join(files), (f"the run's sim actors used the 1-NN simulator ({sims[used]:,} rows) over "
                                          f"the recordings in {DEFAULT_DATA_DIR} (taken as the default --data)")
    return f"physics:{DEFAULT_PARAMS_FILE}", (f"the run's sim actors used the physics plant ({sims[used]:,} rows), "
                                             f"taken as the shipped parameter file (the default --params)")
