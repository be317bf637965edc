"""``preflab bench paper``: the paper's comparison as a resumable grid of runs.

A *cell* is one run: (env, method, demo regime, teacher, label budget, seed). Every cell
is a ``trainer.run`` run (or the ``imitation`` peer, in its own virtual environment, or a
product-path or plain SB3 PPO cell) in its own directory, whose name ends with a hash of
the cell's full settings, so changing a setting makes new cells instead of mixing
results; the report reads only the cells of the grid it is given.

One module per job:

- ``methods``: what the grid can run: its methods (``grid_methods.toml``), demo regimes,
  teachers and paths;
- ``grid``: a :class:`~trainer.bench.grid.Cell`, a :class:`~trainer.bench.grid.GridSpec`
  (checked, its cells in the order they run), and the grid saved in a results directory;
- ``cells``: a cell on disk: its settings and their hash, its directory, finished or not;
- ``runner``: running the grid: the cells left to run, the grid saved in its directory,
  the imitation peer;
- ``on_ray``: the cells as Ray tasks, on a local Ray or a cluster (``--address``),
  stopped by Ctrl-C or SIGTERM (docs/decisions/0012-grid-on-ray.md);
- ``cell_task``: one cell on whichever node: its lock, its process, its timing;
- ``__main__``: a cell's process (``python -m trainer.bench run-cell DIR``);
- ``timing``: a cell's wall and CPU seconds, and the machine's speed (``speed_probe``);
- ``product_cell``: a cell on the product path (server, worker, teacher over REST);
- ``baseline_ppo``: a plain SB3 PPO cell on the true reward (the fair ceiling);
- ``aggregate``: the cells' metrics normalised and summarised (``rounds.csv``,
  ``summary.csv``);
- ``stats``: numbers over seeds (means, the 95 % interval of a mean);
- ``figures``: the report's SVG figures;
- ``targets``: the report's targets table (issue 5's targets, met or missed);
- ``diagnostics``: where the return fell, and how far PPO moved the policy;
- ``markdown``: Markdown values and tables;
- ``report``: a grid's full Markdown report (``benchmarks/results/<grid>/report.md``);
- ``pages``: the pages a reader opens first, one per env (``docs/results/hopper-v5.md``),
  and the index ``docs/results.md``;
- ``headline``: ``benchmarks/headline.json``, the grids' results in one file.
"""
