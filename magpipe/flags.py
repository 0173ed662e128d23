"""The bits of a trajectory's ``flags`` column: plain constants, importable without numba.

A sample may carry several; ``valid`` says whether it counts as a measurement.
"""

F_ACQUIRED = 1  # solved by global acquisition (start, or after a failed check)
F_AMBIGUOUS = 2  # another distinct pose fits the readings as well and the hint cannot decide
F_PREDICTED = 4  # too few channels: pose propagated, not measured
F_OUTSIDE_MAP = 8  # a sensor lay outside its field map
F_PERIOD_UNCERTAIN = 16  # after a gap the motion could not bridge: the period count may be off
F_REJECTED = 32  # a channel's reading was rejected as an outlier
F_OUTSIDE_TABLE = 64  # a calibration table could not correct this sample (outside or empty cell)

NAMES = {
    F_ACQUIRED: "acquired",
    F_AMBIGUOUS: "ambiguous",
    F_PREDICTED: "predicted",
    F_OUTSIDE_MAP: "outside_map",
    F_PERIOD_UNCERTAIN: "period_uncertain",
    F_REJECTED: "rejected",
    F_OUTSIDE_TABLE: "outside_table",
}
