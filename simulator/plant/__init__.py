"""The physics plant: a DC motor and drivetrain with a switchable effect library.

``Plant`` (one wheel, continuous time, for the virtual Arduino), ``PlantDynamics`` (n wheels per
20 ms control step, a ``simulator.dynamics.Dynamics``), ``PlantParams``/``load_params`` (the
parameter file; ``load_params()`` reads the one identified from the real golf-cart sessions).
"""

from simulator.plant.effects import (
           DEFAULT_PARAMS_FILE,
           EFFECTS,
           MOTOR_PARAMS,
           ParamsError,
           PlantParams,
           load_params,
           params_from_document,
)
from simulator.plant.plant import Plant, PlantDynamics

__all__ = ["DEFAULT_PARAMS_FILE", "EFFECTS", "MOTOR_PARAMS", "ParamsError", "Plant", "PlantDynamics",
           "PlantParams", "load_params", "params_from_document"]
