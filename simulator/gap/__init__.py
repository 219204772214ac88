"""Sim-to-real gap diagnosis (``dcmotor gap``): where the gap lies, which unmodelled effect causes it,
how far it shrinks once the effect is added, checked on data whose effect is withheld.

``data`` (loading and splitting ``--real``), ``models`` (the simulator under test, scoring),
``where`` (shares of the gap by region), ``select`` (which effect), ``shrink`` (before/after,
policy gap), ``diagnose`` (the whole run), ``report`` (JSON, Markdown, PNG, Rerun), ``collect``
and ``selftest`` (data from plants with a known effect), ``cli``.
"""

from simulator.gap.cli import main

__all__ = ["main"]
