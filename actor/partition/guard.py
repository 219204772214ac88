"""``python -m actor.partition.guard``: puts the system settings back, whatever becomes of the
process that changed them.

The partitioning process starts it (in a session of its own, ignoring SIGINT, SIGTERM and
SIGHUP, so that neither Ctrl-C nor a kill of its process group reaches it) and tells it, on its
stdin, each change before it makes it (one JSON line ``{"change": {...}}``), and each the machine
refused (``{"refused": {...}}``: nothing to undo). Asked to
(``{"undo": true}``) it undoes them, newest first, answers one line per change
(``{"result": "..."}``) and ``{"done": true}``, and exits. Should its stdin close first (that
process crashed, or was killed with SIGKILL), it undoes them all the same. While a "kworkers"
change holds, it raises the unbound workqueue's threads the kernel makes later too, every
``KWORKER_WATCH_S`` (they start at normal priority).
"""

from __future__ import annotations

import json
import signal
import sys
import threading

from actor.partition.system import KWORKER_WATCH_S, Change, Refused, raise_kworkers, undo


class Watch:
    """Raises the kworker/u* threads the kernel makes later, every ``KWORKER_WATCH_S``, until stopped."""

    def __init__(self, priority: int):
        self.priority, self.stopping = priority, threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        while not self.stopping.wait(KWORKER_WATCH_S):
            try:
                raise_kworkers(self.priority)
            except Refused:
                return

    def stop(self) -> None:
        self.stopping.set()
        self.thread.join()


def main() -> int:
    for name in ("SIGINT", "SIGTERM", "SIGHUP"):
        signal.signal(getattr(signal, name), signal.SIG_IGN)
    changes: list[Change] = []
    asked = False
    watchers: dict[Change, Watch] = {}
    for line in sys.stdin:
        try:
            message = json.loads(line)
        except json.JSONDecodeError:
            continue
        if "change" in message:
            changes.append(Change(**message["change"]))
            if changes[-1].kind == "kworkers":
                watchers[changes[-1]] = Watch(int(changes[-1].value))
        elif "refused" in message:  # the machine refused it: nothing to undo
            refused = Change(**message["refused"])
            changes = [change for change in changes if change != refused]
            if refused in watchers:
                watchers.pop(refused).stop()
        elif message.get("undo"):
            asked = True
            break
    for watch in watchers.values():  # none raises a thread after its undo
        watch.stop()
    results = [undo(change) for change in reversed(changes)]
    out = sys.stdout if asked else sys.stderr
    try:
        for result in results:
            if asked:
                out.write(json.dumps({"result": result}) + "\n")
            else:
                out.write(f"dcmotor partition guard: the process that partitioned the CPUs is gone; {result}\n")
        if asked:
            out.write(json.dumps({"done": True}) + "\n")
        out.flush()
    except OSError:
        pass  # nobody is listening: the settings are back all the same
    return 0


if __name__ == "__main__":
    sys.exit(main())
