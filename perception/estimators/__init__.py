"""Pose estimators behind one interface: `make_estimator(name)` builds one by name."""

from perception.estimators.base import Estimator, estimator_names, make_estimator

__all__ = ["Estimator", "make_estimator", "estimator_names"]
