"""Integrators: fixed RK4, adaptive Dormand-Prince 5(4), and scipy's solvers, with events."""

from .driver import METHODS, Solution, output_grid, solve
from .events import Event, EventRecord
from .rk import RK4, DormandPrince, RungeKutta, StepFailed

__all__ = [
    "solve",
    "Solution",
    "output_grid",
    "METHODS",
    "Event",
    "EventRecord",
    "RungeKutta",
    "RK4",
    "DormandPrince",
    "StepFailed",
]
