"""Bad input on the command line: one line naming the option, file or field, exit status 2, no traceback.

Shared by the commands that learn and simulate (``train``, ``evaluate``, ``reference``, ``reproduce``,
``identify``, ``virtual-cart``, ``gap``). Everything here is checked before any work starts, so a
run is never lost to an input that could have been refused at once. Only the standard library is
imported: a refusal costs no torch import.

- ``Parser``: an ``argparse.ArgumentParser`` whose errors are one line (no usage block) and exit 2.
- ``whole``, ``number``: argparse ``type=`` functions that refuse out-of-range values by name.
- ``input_file``, ``output_dir``, ``output_file``: a file to read, a folder or file to write, checked.
- ``read_json``: a JSON file's document, or an error naming the file and what it should have been.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import tempfile
from pathlib import Path
from typing import Callable, NoReturn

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
