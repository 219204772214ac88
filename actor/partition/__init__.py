"""The CPUs split between the control loop and everything else, and put back afterwards.

| module   | what                                                                             |
|----------|----------------------------------------------------------------------------------|
| ``core`` | ``Partition``: decide, set, place processes, say it in one line, put it all back  |
| ``cpus`` | CPU lists and masks, the CPUs usable here, the split (``choose``)                  |
| ``system`` | the system settings (the unbound workqueue, cpusets, a USB latency timer), each with its undo |
| ``guard`` | the process that undoes them, whatever becomes of the one that made them          |
"""

from actor.partition.core import Partition, Refused, check_request, set_affinity
from actor.partition.cpus import CpuListError, Split, choose, format_list, parse_list

__all__ = ["CpuListError", "Partition", "Refused", "Split", "check_request", "choose", "format_list", "parse_list",
           "set_affinity"]
