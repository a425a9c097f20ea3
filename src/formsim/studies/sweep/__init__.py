"""Parameter sweeps and Monte Carlo: grids of scenarios, seeded initial states, Dask blocks.

A sweep is the product of one or more grid axes (scenario dotted keys, each with a list
of values) times ``samples`` seeded initial states per grid point. Runs are numbered
point-major (``run = point * samples + sample``) and cut into blocks of ``block_size``
consecutive runs; each block is one Dask task that calls :func:`formsim.simulate_batch`
once per grid point it touches and returns a :class:`pyarrow.Table`. The driver writes
each finished block at once as ``parts/block-NNNNNN.parquet`` (temporary name, fsync,
``os.replace``), beside ``manifest.json`` that defines the sweep, so ``resume=True``
computes only the missing blocks. See ``docs/sweeps.md``.

Sample ``s`` of grid point ``p`` draws from ``numpy.random.default_rng(SeedSequence(seed,
spawn_key=(p, s)))``, so results do not depend on the block size or the worker count.

Modules: :mod:`.grid` (axes and ``--grid`` parsing), :mod:`.plan` (the validated sweep
and its blocks), :mod:`.table` (the results table and one block's runs),
:mod:`.store` (manifest, parts, lock), :mod:`.run` (execution, Dask, resume) and
:mod:`.summary` (summaries and heatmaps). Initial states and scenario data are shared
with tuning: :mod:`formsim.studies.initial_states`, :mod:`formsim.studies.scenarios`.
"""

from __future__ import annotations

from ..initial_states import DEFAULT_INIT, InitSpec, initial_state, parse_init
from ..scenarios import scenario_data
from .grid import GridAxis, parse_grid, parse_grid_option
from .plan import SweepPlan, default_block_size, plan_sweep
from .run import SweepError, SweepStats, run_sweep
from .store import load_results, read_manifest
from .summary import summarize, write_summary
from .table import METRIC_COLUMNS

__all__ = [
    "GridAxis",
    "InitSpec",
    "SweepPlan",
    "SweepStats",
    "SweepError",
    "parse_grid",
    "parse_grid_option",
    "parse_init",
    "plan_sweep",
    "initial_state",
    "run_sweep",
    "load_results",
    "read_manifest",
    "summarize",
    "write_summary",
    "scenario_data",
    "default_block_size",
    "DEFAULT_INIT",
    "METRIC_COLUMNS",
]
