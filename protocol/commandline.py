"""Bad input on the command line: one line naming the option, file or field, exit status 2, no traceback.

Shared by the commands that learn and simulate (``train``, ``evaluate``, ``reference``, ``reproduce``,
``identify``, ``virtual-cart``, ``gap``). Everything here is checked before any work starts, so a
run is never lost to an input that could have been refused at once. Only the standard library is
imported: a refusal costs no torch import.

- ``Parser``: an ``argparse.ArgumentParser`` whose errors are one line (no usage block) and exit 2.
- ``whole``, ``number``: argparse ``type=`` functions that refuse out-of-range values by name.
- ``input_file``, ``output_dir``, ``output_file``: a file to read, a folder or file to write, checked.
- ``read_json``: a JSON file's document, or an error naming the file and what it should have been.
- ``settings_options``, ``settings_from``: one flag per field of a settings dataclass (its type, its
  docstring as help, its default written once, in the dataclass), and the settings the flags give.
- ``stop_event``: how a process stops: SIGINT or SIGTERM (or ``seconds`` passing) set one event;
  ``ignore_stop_signals``, the one exception: a helper process its parent stops in order.
"""

from __future__ import annotations

import argparse
import ast
import dataclasses
import functools
import inspect
import json
import math
import os
import signal
import sys
import tempfile
import textwrap
import threading
import typing
from pathlib import Path
from typing import Any, Callable, Iterable, NoReturn

USAGE_ERROR = 2
"""The exit status of every refused input (as argparse's own)."""


class InputError(ValueError):
    """An input a command cannot work from; the message names the option, file or field."""


class Parser(argparse.ArgumentParser):
    """argparse, with every error one line on stderr (``prog: message``) and exit status 2."""

    def error(self, message: str) -> NoReturn:
        fail(self.prog, message)


def fail(prog: str, message: object) -> NoReturn:
    """Print ``prog: message`` as one line on stderr and exit with status 2."""
    print(f"{prog}: {one_line(message)}", file=sys.stderr)
    raise SystemExit(USAGE_ERROR)


def one_line(message: object) -> str:
    """A message folded onto one line (a compiler's or a library's text may span several)."""
    return " ".join(str(message).split())


def whole(minimum: int | None = None, maximum: int | None = None) -> Callable[[str], int]:
    """An argparse type: a whole number within [minimum, maximum]."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None
        _check_range(value, text, minimum, maximum)
        return value

    parse.__name__ = "whole number"
    return parse


def number(minimum: float | None = None, maximum: float | None = None, *, above: bool = False) -> Callable[[str], float]:
    """An argparse type: a finite number within [minimum, maximum] (``above``: strictly above minimum)."""

    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
        if not math.isfinite(value):
            raise argparse.ArgumentTypeError(f"expected a finite number, got {text!r}")
        if above and minimum is not None and value <= minimum:
            raise argparse.ArgumentTypeError(f"must be > {minimum:g}, got {text}")
        _check_range(value, text, None if above else minimum, maximum)
        return value

    parse.__name__ = "number"
    return parse


def _check_range(value: float, text: str, minimum: float | None, maximum: float | None) -> None:
    if minimum is not None and maximum is not None and not minimum <= value <= maximum:
        raise argparse.ArgumentTypeError(f"must lie in {minimum:g}..{maximum:g}, got {text}")
    if minimum is not None and value < minimum:
        raise argparse.ArgumentTypeError(f"must be >= {minimum:g}, got {text}")
    if maximum is not None and value > maximum:
        raise argparse.ArgumentTypeError(f"must be <= {maximum:g}, got {text}")


def input_file(path: str | os.PathLike, what: str) -> Path:
    """``path`` if it is a readable file; else InputError naming it (``what``: e.g. "--params")."""
    path = Path(path)
    if not path.exists():
        raise InputError(f"{what} {path}: no such file")
    if path.is_dir():
        raise InputError(f"{what} {path}: is a directory, not a file")
    try:
        with path.open("rb") as handle:
            handle.read(1)
    except OSError as error:
        raise InputError(f"{what} {path}: cannot be read ({error.strerror or error})") from None
    return path


def output_dir(path: str | os.PathLike, what: str = "--out") -> Path:
    """Create the folder ``path`` (and its parents) and prove a file can be written in it.

    Called after every other input has been checked and before any work: a run must not train for
    minutes and then find that it cannot save what it learned."""
    path = Path(path)
    problem = _folder_problem(path)
    if problem:
        raise InputError(f"{what} {path}: {problem}")
    return path


def output_file(path: str | os.PathLike, what: str = "--out") -> Path:
    """``path`` if a file can be written there (its folder is created); refuses a folder."""
    path = Path(path)
    if path.is_dir():
        raise InputError(f"{what} {path}: is a folder; give a file name")
    problem = _folder_problem(path.parent)
    if problem:
        raise InputError(f"{what} {path}: its folder {path.parent}: {problem}")
    if path.exists() and not os.access(path, os.W_OK):
        raise InputError(f"{what} {path}: exists and cannot be written")
    return path


def _folder_problem(path: Path) -> str | None:
    """Why no file can be written in folder ``path`` (created if absent), or None."""
    if path.exists() and not path.is_dir():
        return "exists and is not a folder"
    try:
        path.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=path, prefix=".write-check-"):
            pass
    except OSError as error:
        return f"cannot create or write this folder ({error.strerror or error})"
    return None


def read_json(path: Path, what: str, error: type[Exception] = InputError):
    """The JSON document in ``path``; else ``error`` naming the file and ``what`` it should be
    (e.g. "policy file"): missing, a folder, unreadable, not UTF-8 text or not JSON."""
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise error(f"{path}: no such {what}") from None
    except IsADirectoryError:
        raise error(f"{path}: is a directory, not a {what}") from None
    except OSError as problem:
        raise error(f"{path}: cannot read {what} ({problem.strerror or problem})") from None
    except UnicodeDecodeError as problem:
        raise error(f"{path}: not a JSON {what} (not UTF-8 text: byte {problem.start})") from None
    try:
        return json.loads(text)
    except (json.JSONDecodeError, RecursionError) as problem:
        raise error(f"{path}: not a JSON {what} ({problem})") from None


# --- flags from a settings dataclass ---------------------------------------------------------------

def settings_options(parser: argparse.ArgumentParser, cls: type, fields: Iterable[str], title: str | None = None) -> None:
    """Add ``--a-field`` for each named field of dataclass ``cls``: bool fields as ``--x/--no-x``, int
    and float fields checked as ``whole``/``number`` (bounds from a ``msgspec.Meta`` in the annotation),
    str fields with the choices of a ``Literal``; help is the field's docstring, the default shown is
    the dataclass's own (the flag's own default is None: ``settings_from`` keeps the dataclass's)."""
    group = parser.add_argument_group(title) if title else parser
    docs = field_docs(cls)
    known = {f.name: f for f in dataclasses.fields(cls)}
    hints = typing.get_type_hints(cls, include_extras=True)
    for name in fields:
        if name not in known:
            raise ValueError(f"{cls.__name__} has no field {name!r}")
        field = known[name]
        default = field.default if field.default is not dataclasses.MISSING else (
            field.default_factory() if field.default_factory is not dataclasses.MISSING else None)
        kind, bounds, choices = _flag_type(hints[name])
        flag = "--" + name.replace("_", "-")
        help_text = f"{docs.get(name, name).rstrip('.')} (default {default!r})"
        if kind is bool:
            group.add_argument(flag, dest=name, action=argparse.BooleanOptionalAction, default=None, help=help_text)
        elif kind is int:
            low = bounds["minimum"] + 1 if bounds["above"] else bounds["minimum"]
            group.add_argument(flag, dest=name, type=whole(low, bounds["maximum"]), default=None, help=help_text)
        elif kind is float:
            group.add_argument(flag, dest=name, type=number(**bounds), default=None, help=help_text)
        elif kind is str:
            group.add_argument(flag, dest=name, choices=choices, default=None, help=help_text)
        else:
            raise ValueError(f"{cls.__name__}.{name}: no flag for a field of type {hints[name]!r}")


def settings_from(args: argparse.Namespace, cls: type, base: Any = None, **changes: Any) -> Any:
    """``base`` (default: ``cls()``) with every field whose flag was given, and ``changes``, replaced."""
    given = {f.name: getattr(args, f.name) for f in dataclasses.fields(cls) if getattr(args, f.name, None) is not None}
    return dataclasses.replace(cls() if base is None else base, **{**given, **changes})


@functools.cache
def field_docs(cls: type) -> dict[str, str]:
    """The docstring under each field of a dataclass (``name: type = value`` then a string), folded to one line."""
    docs: dict[str, str] = {}
    for klass in reversed(cls.__mro__):
        if not dataclasses.is_dataclass(klass):
            continue
        try:
            source = textwrap.dedent(inspect.getsource(klass))
        except (OSError, TypeError):
            continue
        body = ast.parse(source).body[0].body
        for node, after in zip(body, body[1:]):
            if isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name) and isinstance(after, ast.Expr) \
                    and isinstance(after.value, ast.Constant) and isinstance(after.value.value, str):
                docs[node.target.id] = one_line(after.value.value)
    return docs


def _flag_type(annotation: Any) -> tuple[type | None, dict, tuple | None]:
    """(base type, bounds as ``number``'s keywords, choices) of a field annotation."""
    bounds: dict = {"minimum": None, "maximum": None, "above": False}
    if typing.get_origin(annotation) is typing.Annotated:
        annotation, *extras = typing.get_args(annotation)
        for meta in extras:
            if getattr(meta, "ge", None) is not None:
                bounds["minimum"] = meta.ge
            elif getattr(meta, "gt", None) is not None:
                bounds.update(minimum=meta.gt, above=True)
            if getattr(meta, "le", None) is not None:
                bounds["maximum"] = meta.le
    if typing.get_origin(annotation) is typing.Literal:
        choices = typing.get_args(annotation)
        return type(choices[0]), bounds, tuple(choices)
    if annotation in (bool, int, float, str):
        return annotation, bounds, None
    return None, bounds, None


# --- how a process stops ----------------------------------------------------------------------------

def default_state_dir(run: str, role: str) -> Path:
    """Where a role of a run keeps its state (journal, dataset, checkpoints) unless told:
    ``$XDG_STATE_HOME/dcmotor-rl/<run>/<role>`` (default ``~/.local/state/...``)."""
    base = Path(os.environ.get("XDG_STATE_HOME", Path.home() / ".local" / "state"))
    return base / "dcmotor-rl" / run / role


def stop_event(seconds: float | None = None) -> threading.Event:
    """An event set by SIGINT or SIGTERM, or once ``seconds`` have passed (None: never by time).

    Every long-running command stops this way: its loop polls the event, finishes what it is doing
    and closes in order (an actor commands the motor 0, a learner writes its checkpoint). The one
    exception is a helper process its parent stops in order: ``ignore_stop_signals``."""
    stop = threading.Event()
    for signum in (signal.SIGINT, signal.SIGTERM):
        signal.signal(signum, lambda *_: stop.set())
    if seconds is not None:
        timer = threading.Timer(seconds, stop.set)
        timer.daemon = True
        timer.start()
    return stop


def ignore_stop_signals() -> None:
    """The one exception to ``stop_event``: a helper process that its parent stops in order ignores
    SIGINT and SIGTERM (a Ctrl-C reaches the whole process group). The hardware actor's courier is
    one: its control loop stops first (the motor commanded 0), then the courier sees the loop has
    stopped, sends what is left in the ring and exits."""
    for signum in (signal.SIGINT, signal.SIGTERM):
        signal.signal(signum, signal.SIG_IGN)


# --- how a process yields the CPU -------------------------------------------------------------------

AUTOGROUP = Path("/proc/self/autogroup")


def autogroup_nice(path: Path = AUTOGROUP) -> int | None:
    """This process's session group's niceness, or None where it is in no autogroup: a kernel
    without them, autogroups switched off, or a task group of its own (a container's cgroup; the
    kernel then prints nothing)."""
    try:
        fields = path.read_text().split()  # "/autogroup-1787 nice 0"
    except OSError:
        return None
    return int(fields[-1]) if len(fields) == 3 and fields[1] == "nice" else None


def lower_priority(niceness: int) -> None:
    """Raise this process's niceness by ``niceness``, and make it count against other sessions too.

    With the kernel's autogroups (``/proc/sys/kernel/sched_autogroup_enabled``, on by default in
    most distributions) the CPU is shared between sessions first and a niceness only weighs within
    one session; every process ``dcmotor up`` starts leads a session of its own, so four sims at
    niceness 10 took as much CPU as four processes at 0, and the learner's fit starved (chaos: an
    iteration every 8 s). A session leader therefore also sets its session group's niceness; a
    process that shares its session (a shell's) leaves the group alone, as that would slow the rest."""
    os.nice(niceness)
    if os.getsid(0) != os.getpid() or autogroup_nice() is None:
        return
    try:
        AUTOGROUP.write_text(f"{niceness}\n")
    except OSError:
        pass  # no autogroups in this kernel, or not permitted: the process niceness still holds
