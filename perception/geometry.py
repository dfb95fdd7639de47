"""Deprecated: the geometry lives in the top-level `geometry` package now (issue 20).

Kept only for the modules that still import from here and were being changed by others when
the package moved: `tasks/evaluation/episode.py`, `tasks/wrappers.py` (`invert`) and
`perception/estimators/rgbd.py` (`project`). Import from `geometry` instead; once those three
do, delete this file and its entries in tests/test_layering.py's allow-list.
"""

from geometry import invert, project

__all__ = ["invert", "project"]
