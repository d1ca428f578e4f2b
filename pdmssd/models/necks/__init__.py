"""Necks between the point backbone and the head (PDM-SSD's Point Dilation Mechanism).

Every module of this folder is imported (and so registered) with the package: a new file needs no edit here.
"""
from pdmssd.registry import import_submodules

import_submodules(__name__, __path__)
from pdmssd.models.necks.pdm_neck import PDM_MODES, PDMNeck  # noqa: E402,F401  (public names)
