"""Registration, pose estimators, the corner network, metrics, training.

The core (geometry, heatmaps, PnP, metrics, the network, estimators) imports neither `sim`
nor `scenes`; only the synthetic-data modules do.
"""

from perception.exceptions import (
    CheckpointError,
    InvalidInputError,
    PerceptionError,
    RecordError,
    UnknownEstimatorError,
)

__all__ = [
    "PerceptionError",
    "InvalidInputError",
    "RecordError",
    "CheckpointError",
    "UnknownEstimatorError",
]
