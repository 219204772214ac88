"""The virtual Arduino: the physics plant behind a pseudo-terminal, speaking the firmware's protocol.

Every protocol decision is ``protocol.firmware_logic.FirmwareLogic``'s; this module supplies
what the firmware's hardware would: the clock (loop tops scheduled absolutely on a 1 ms grid,
sleep until just before a deadline then spin), the serial port (a pty), the motor and encoder
(``simulator.plant.Plant``, advanced over exactly the time each voltage is applied) and faults.

The plant is advanced as soon as the voltage for the rest of a loop is known (after the answer
or the timeout), so at the next loop top only the snapshot remains to do and the status leaves
on time.
"""

from __future__ import annotations

import os
import select
import threading
import time
import tty
from types import TracebackType
from typing import Any, Iterable

from protocol.firmware import PERIOD_MS, TIMEOUT_MS
from protocol.firmware_logic import REPLY_MS_MAX, FirmwareLogic
from simulator.virtual_cart.arrivals import ArrivalReader
from simulator.virtual_cart.faults import FaultInjector, FaultPlan
from simulator.virtual_cart.record import Recorder
from simulator.virtual_cart.socket_port import SocketPort

MS = 1_000_000
"""Nanoseconds per millisecond."""
DEFAULT_SPIN_S = 0.0007
"""How long before a deadline sleeping stops and spinning starts (covers the OS's wake-up lag)."""


class _Stopped(Exception):
    """The loop was asked to stop (stop(), duration reached) while waiting."""


class _Unplugged(Exception):
    """The unplug fault's time came while the device was waiting (for a byte, or for a loop top)."""


class VirtualCart:
    """One virtual Arduino. ``start()`` runs it in a thread; ``run()`` in the calling thread.

    Use as a context manager in tests::

        with VirtualCart(seed=1) as cart:        # started
            SerialCart(cart.port) ...
        cart.records                              # what it did
    """

    def __init__(
        self,
        params_path: str | os.PathLike | None = None,
        effects_off: Iterable[str] = (),
        seed: int | None = 0,
        start_position: float = 0.0,
        faults: FaultPlan = FaultPlan(),
        record_path: str | os.PathLike | None = None,
        duration_s: float | None = None,
        keep_records: bool = True,
        spin_s: float = DEFAULT_SPIN_S,
        realtime_priority: int = 0,
        socket_path: str | os.PathLike | None = None,
    ) -> None:
        if duration_s is not None and duration_s <= 0:
            raise ValueError(f"--duration must be > 0 seconds, got {duration_s}")
        if not -10.0 <= start_position <= 10.0:
            raise ValueError(f"--start-position must be a wheel position in revolutions, got {start_position}")
        # Build the plant now, so a bad parameter file or effect name fails in the caller.
        from simulator.plant import (  # imported here: the plant is a heavier dependency
            Plant,
            load_params,
        )

        params = load_params(params_path)
        self.effects_off = list(effects_off)
        if self.effects_off:
            params = params.with_effects(off=self.effects_off)
        self.plant = Plant(params, seed=seed)
        self.plant.reset(start_position)
        self.params_path = str(params_path) if params_path is not None else None
        self.seed = seed
        self.faults = faults
        self.duration_s = duration_s
        self.spin_ns = int(spin_s * 1e9)
        self.realtime_priority = realtime_priority
        """SCHED_FIFO priority of the device loop's thread (0: normal): a microcontroller is never
        descheduled, so a loaded PC must not make the virtual one late."""
        self.socket_path = socket_path
        """Serve on a UNIX socket here instead of a pty (``socket_port``: no kernel worker between
        the device and the PC, as with a microcontroller's UART); the port is then ``unix://PATH``."""
        self._socket: SocketPort | None = None
        self.logic = FirmwareLogic()
        self._injector = FaultInjector(faults, seed)
        self._recorder = Recorder(record_path, keep=keep_records)
        self._master: int | None = None
        self._slave: int | None = None
        self._wake_read, self._wake_write = os.pipe()
        self._stop = threading.Event()
        self._stop_lock = threading.Lock()
        self._thread: threading.Thread | None = None
        self._unplug_ns: int | None = None
        """When the unplug fault fires (perf_counter_ns), set when the loop starts."""
        self.port: str | None = None
        """The pty's slave path (open it with pyserial); set by open()."""
        self.end_reason: str | None = None
        self.failure: BaseException | None = None
        """The exception that ended the loop, if one did."""

    # -- lifecycle -------------------------------------------------------------------------

    @property
    def records(self) -> list[dict[str, Any]]:
        return list(self._recorder.records)

    def open(self) -> str:
        """Create the pseudo-terminal (raw mode) and return its slave path (or the socket, and
        its ``unix://`` URL)."""
        if self._master is None and self.socket_path is not None:
            self._socket = SocketPort(self.socket_path)
            self._master, self.port = self._socket.fd, self._socket.url
        elif self._master is None:
            self._master, self._slave = os.openpty()
            # Raw: no echo, no line editing, no CR/LF mapping; every byte passes unchanged. The
            # slave fd stays open here so the master never sees EIO while no client is attached.
            tty.setraw(self._slave)
            os.set_blocking(self._master, False)
            self.port = os.ttyname(self._slave)
        return self.port

    def start(self) -> "VirtualCart":
        self.open()
        if self._thread is None:
            self._thread = threading.Thread(target=self.run, name=f"virtual-cart {self.port}", daemon=True)
            self._thread.start()
        return self

    def stop(self, timeout_s: float = 2.0) -> None:
        """Stop the loop, wait for it, close the port (idempotent, callable from any thread)."""
        with self._stop_lock:
            self._stop_locked(timeout_s)

    def _stop_locked(self, timeout_s: float) -> None:
        self._stop.set()
        if self._wake_write >= 0:
            try:
                os.write(self._wake_write, b"x")
            except OSError:
                pass
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout_s)
        self._close_port()
        self._recorder.close()
        if self._thread is None or not self._thread.is_alive():
            for fd in (self._wake_read, self._wake_write):
                if fd >= 0:
                    os.close(fd)
            self._wake_read = self._wake_write = -1

    def wait(self, timeout_s: float | None = None) -> bool:
        """Wait for the loop to end by itself (duration, unplug); True if it has."""
        if self._thread is None:
            return True
        self._thread.join(timeout_s)
        return not self._thread.is_alive()

    def __enter__(self) -> "VirtualCart":
        return self.start()

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None) -> None:
        self.stop()

    def _close_port(self) -> None:
        arrivals, self._arrivals = getattr(self, "_arrivals", None), None
        if arrivals is not None:  # it reads the port: stopped before the port closes
            arrivals.stop()
        if self._socket is not None:  # it owns the descriptor the loop used
            self._master, self._socket, port = None, None, self._socket
            port.close()
        for name in ("_master", "_slave"):
            fd = getattr(self, name)
            setattr(self, name, None)
            if fd is not None:
                try:
                    os.close(fd)
                except OSError:
                    pass

    # -- the firmware's main loop ----------------------------------------------------------

    def run(self) -> str:
        """Run the loop until the duration, an unplug fault or stop(); returns why it ended."""
        self.open()
        if self.realtime_priority > 0:
            try:
                os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(self.realtime_priority))
            except (PermissionError, OSError) as error:
                self._recorder.add("warning", text=f"real-time priority not permitted: {error}")
        self._arrivals = ArrivalReader(self._master, self.realtime_priority).start()
        self._sent_ns = 0
        self._start_ns = time.perf_counter_ns()
        # A pulled cable does not wait for a loop top: the waits end at this instant too, the
        # silent wait for a PC after a timeout included (which may otherwise last for ever).
        self._unplug_ns = (None if self.faults.unplug_at_s is None
                           else self._start_ns + int(self.faults.unplug_at_s * 1e9))
        self._recorder.add("start", self._start_ns, port=self.port, seed=self.seed, params=self.params_path,
                           effects_off=self.effects_off, faults=vars(self.faults),
                           clock="perf_counter_ns (CLOCK_MONOTONIC)")
        try:
            self.end_reason = self._loop()
        except _Stopped as stopped:
            self.end_reason = str(stopped)
        except BaseException as error:  # recorded, then re-raised: a crash must not look like an end
            self.end_reason = "error"
            self.failure = error
            self._recorder.add("end", reason="error", error=repr(error))
            self._close_port()
            raise
        self._recorder.add("end", reason=self.end_reason)
        self._close_port()
        return self.end_reason

    def _loop(self) -> str:
        self._loop_index = 0
        try:
            return self._loop_body()
        except _Unplugged:
            self._injector.unplugged = True
            return self._unplug(self._loop_index, waiting=True)

    def _unplug(self, loop: int, waiting: bool) -> str:
        """The unplug fault: record it, close the port (the PC's reads fail as on a pulled cable)."""
        self._recorder.add("fault", kind="unplug", loop=loop, waiting=waiting)
        self._close_port()
        return "unplugged"

    def _loop_body(self) -> str:
        logic, plant = self.logic, self.plant
        top = self._start_ns
        plant_ns = top  # the real time the plant's state stands for
        counts = plant.encoder_counts()
        loop = 0
        while True:
            self._loop_index = loop
            since_start_s = (top - self._start_ns) / 1e9
            if self._stop.is_set():
                return "stopped"
            if self.duration_s is not None and since_start_s >= self.duration_s:
                return "duration"
            if self._injector.unplug_due(since_start_s):
                return self._unplug(loop, waiting=False)
            if self._injector.stall_due(since_start_s):
                # Frozen: no I/O, but the motor driver keeps the PWM it was given.
                resume = top + int(self.faults.stall_ms * MS)
                self._recorder.add("fault", kind="stall", loop=loop, ms=self.faults.stall_ms)
                self._sleep_until(resume)
                plant.advance(logic.voltage, (resume - plant_ns) / 1e9)  # long: do it before the new top
                top = self._next_tick(time.perf_counter_ns())
                plant.advance(logic.voltage, (top - resume) / 1e9)
                plant_ns, counts = top, plant.encoder_counts()

            frame, voltage = logic.begin_loop(counts, 0)  # the plant has no quadrature decoder errors
            sent, faults = self._injector.mangle(frame, loop)
            sent_ns = self._send(sent, loop)
            self._recorder.add("status", sent_ns, loop=loop, counts=counts, error=logic.error,
                               reply_ms=None if logic.error else min(logic.reply_ms, REPLY_MS_MAX), voltage=voltage,
                               bytes=sent.hex(), position_rev=round(plant.position_rev, 6))
            for fault in faults:
                self._recorder.add("fault", sent_ns, **fault)

            # The firmware counts from its loop top, where it also sends; should this process have
            # sent late, count from the send, so that our lateness is not charged to the PC.
            timeout_at = sent_ns + TIMEOUT_MS * MS
            arrival = self._receive(timeout_at)
            if arrival is not None and arrival[1] < timeout_at:
                command, arrived_ns = arrival
                elapsed_ms = (arrived_ns - sent_ns) // MS
                logic.command_received(command, elapsed_ms)
                self._recorder.add("command", arrived_ns, loop=loop, byte=command,
                                   reply_ms=round((arrived_ns - sent_ns) / MS, 4), elapsed_ms=elapsed_ms, discarded=False,
                                   taken_ms=round((time.perf_counter_ns() - arrived_ns) / MS, 4))
                next_top = top + PERIOD_MS * MS if elapsed_ms < PERIOD_MS else self._next_tick(arrived_ns)
                next_top = self._skip_missed(next_top)
                plant.advance(voltage, (next_top - plant_ns) / 1e9)
            else:
                plant.advance(voltage, (timeout_at - plant_ns) / 1e9)
                logic.timed_out()
                self._recorder.add("timeout", timeout_at, loop=loop)
                plant_ns = timeout_at
                # Silent until a byte arrives; that byte answers a stale status and is discarded.
                command, arrived_ns = arrival if arrival is not None else self._receive(None)
                elapsed_ms = (arrived_ns - sent_ns) // MS
                logic.command_received(command, elapsed_ms)
                self._recorder.add("command", arrived_ns, loop=loop, byte=command,
                                   reply_ms=round((arrived_ns - sent_ns) / MS, 4), elapsed_ms=elapsed_ms, discarded=True,
                                   taken_ms=round((time.perf_counter_ns() - arrived_ns) / MS, 4))
                next_top = self._next_tick(arrived_ns)
                plant.advance(logic.voltage, (next_top - plant_ns) / 1e9)
            plant_ns, counts = next_top, plant.encoder_counts()
            self._sleep_until(next_top)
            top = next_top
            loop += 1

    # -- the hardware: clock and port ------------------------------------------------------

    @staticmethod
    def _skip_missed(next_top: int) -> int:
        """Keep the 20 ms grid, but if this process was held up for whole periods, skip them
        rather than send a burst of statuses to catch up."""
        behind = time.perf_counter_ns() - next_top
        if behind > PERIOD_MS * MS:
            next_top += (behind // (PERIOD_MS * MS)) * PERIOD_MS * MS
        return next_top

    def _next_tick(self, t_ns: int) -> int:
        """The first 1 ms tick of the device's clock strictly after ``t_ns``."""
        return self._start_ns + ((t_ns - self._start_ns) // MS + 1) * MS

    def _sleep_until(self, deadline_ns: int) -> None:
        """Sleep (waking early on stop) until just before the deadline, then spin to it; an unplug
        due before the deadline ends the sleep at its time."""
        if self._unplug_ns is not None and self._unplug_ns < deadline_ns and not self._injector.unplugged:
            self._sleep_until(self._unplug_ns)
            raise _Unplugged()
        while True:
            remaining = deadline_ns - time.perf_counter_ns()
            if remaining <= self.spin_ns:
                break
            ready, _, _ = select.select([self._wake_read], [], [], (remaining - self.spin_ns) / 1e9)
            if ready:
                raise _Stopped("stopped")
        while time.perf_counter_ns() < deadline_ns:
            pass

    def _send(self, data: bytes, loop: int) -> int:
        sent_ns = self._sent_ns = time.perf_counter_ns()
        if data and self._master is not None:
            try:
                written = os.write(self._master, data)
            except BlockingIOError:
                written = 0  # nobody reads the port and its buffer is full: the bytes are lost
            except (BrokenPipeError, ConnectionResetError):
                written = len(data)  # a socket with no client: the bytes go nowhere, as a UART's do
            if written < len(data):
                self._recorder.add("fault", kind="overflow", loop=loop, lost=len(data) - written)
        return sent_ns

    def _receive(self, deadline_ns: int | None) -> tuple[int, int] | None:
        """The next command byte and when it arrived (``ArrivalReader``'s stamp, never before the
        status it answers was sent), or None at the deadline.

        With no deadline, waits until a byte comes, the duration ends, the unplug fault's time
        comes (``_Unplugged``) or stop() is called."""
        end_ns = None if self.duration_s is None else self._start_ns + int(self.duration_s * 1e9)
        unplug_ns = None if self._injector.unplugged else self._unplug_ns
        ends = [t for t in (deadline_ns, end_ns, unplug_ns) if t is not None]
        limit = min(ends) if ends else None
        arrivals = self._arrivals
        while True:
            taken = arrivals.take()
            if taken is not None:  # on time if it came before the deadline, however late we look
                return taken[0], max(taken[1], self._sent_ns)
            if arrivals.failure is not None:
                raise arrivals.failure
            timeout = None if limit is None else max(limit - time.perf_counter_ns(), 0) / 1e9
            ready, _, _ = select.select([arrivals.ready_fd, self._wake_read], [], [], timeout if timeout is None
                                        else min(timeout, 0.1))
            if self._wake_read in ready:
                raise _Stopped("stopped")
            if arrivals.ready_fd in ready:
                continue
            now = time.perf_counter_ns()
            if limit is not None and now >= limit:
                if arrivals.waiting:
                    continue  # a byte the reader stamped while we woke: its stamp says whether in time
                if deadline_ns is not None and deadline_ns <= limit:
                    return None
                if unplug_ns is not None and unplug_ns <= limit:
                    raise _Unplugged()
                raise _Stopped("duration")
