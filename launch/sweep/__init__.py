"""``corral sweep``: a grid or a random sample over seeds and scenario fields, run on local workers or
a Dask cluster, resumable, into one table with figures (docs/sweep.md).

- :mod:`launch.sweep.spec`: SPEC.toml and its cells;
- :mod:`launch.sweep.cell`: one cell's task, run and record (what a worker does);
- :mod:`launch.sweep.driver`: the workers, the cell files, the table, the command line;
- :mod:`launch.sweep.figures`: the distributions and the breach heatmap.
"""

from launch.sweep.driver import main, sweep

__all__ = ["main", "sweep"]
