"""The virtual Arduino: the physics plant on a pseudo-terminal, speaking the firmware's protocol.

``VirtualCart`` (Python API, a context manager) and ``main`` (``dcmotor virtual-cart``).
"""

from simulator.virtual_cart.cli import main
from simulator.virtual_cart.device import VirtualCart
from simulator.virtual_cart.faults import FaultPlan
from simulator.virtual_cart.record import (
    read_records,
    reply_times_ms,
    status_periods_ms,
    summary_ms,
)

__all__ = ["FaultPlan", "VirtualCart", "main", "read_records", "reply_times_ms", "status_periods_ms", "summary_ms"]
