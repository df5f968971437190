"""`uam review`: a flight log read back into the metrics, plots and report of one flight (or two side by side).

Pure core, thin shell: `load` reads a log into columns (one pass, decoding only what the review needs), `metrics`
turns them into numbers with units in their keys, `limits` checks them against a YAML file, `report` and `plots`
present them, `command` is the CLI.
"""

from companion.review.load import Flight, NotAFlightLog, load_flight
from companion.review.metrics import force_error_stats, mission_aborts, percentile, review_metrics

__all__ = [
    "Flight",
    "NotAFlightLog",
    "force_error_stats",
    "load_flight",
    "mission_aborts",
    "percentile",
    "review_metrics",
]
