"""Multi-robot simulation of the paper's Problems 2 and 3, its audit, traces and baselines.

- :mod:`.workload`: back-and-forth tasks between side tables, random delays;
- :mod:`.simulation`: the discrete-time, ordered-update simulation and the
  pure batch function :func:`~.simulation.run_batch` (the EPF stage calls it);
- :mod:`.audit`: the continuous capsule-overlap audit of a trace;
- :mod:`.trace`: the JSON Lines trace format (DESIGN.md §10);
- :mod:`.potential_fields`: the Khatib baseline of Table III;
- :mod:`.tables`: the rows of Tables II and III and the potential-field sweep.
"""
