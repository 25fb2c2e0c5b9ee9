"""The measurement: the sequence of one run, its planning, settling and reading of the device.

- :mod:`.sequence`: :func:`run_measurement` and the run's state object :class:`MeasurementRun`;
- :mod:`.planning`: the adaptive frequencies and the planned device time;
- :mod:`.settling`: when the grip and each excitation have settled;
- :mod:`.recorder`: :class:`BlockReader`, the one reader of the device, and the abort.
"""

from .planning import (
    ADAPTIVE_RANGE,
    PLANNED_FREQUENCIES,
    PROBE_FREQUENCIES,
    PROBE_PERIODS,
    choose_frequencies,
    plan_duration,
)
from .recorder import BlockReader, MeasurementAborted
from .sequence import MeasurementRun, run_measurement

__all__ = [
    "run_measurement",
    "MeasurementRun",
    "MeasurementAborted",
    "BlockReader",
    "plan_duration",
    "choose_frequencies",
    "PROBE_FREQUENCIES",
    "PROBE_PERIODS",
    "ADAPTIVE_RANGE",
    "PLANNED_FREQUENCIES",
]
