"""`uam campaign`: many rehearsals over swept or randomized scenarios, and the envelope they measure.

- `scenario`: what a campaign sweeps (a YAML file: fixed values, uniform ranges, choices) and the run it draws
  for each index (from the campaign's seed and the index alone: the same run on any worker, in any order).
- `runner`: one run (the SITL and the companion back to back in the worker's process over the in-memory MAVLink
  transport, `uam rehearse --in-process`), and the executors that spread runs over this machine's cores or a Dask
  cluster.
- `results`: the run table (CSV and JSON lines, appended as runs finish, so an interrupted campaign resumes), the
  summary (success rate, hold-error distribution, aborts by cause, runs per minute) and the envelope plots.
- `command`: the command line.
"""
