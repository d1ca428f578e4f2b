"""Detectors (registered in pdmssd.registry.DETECTORS at import).

Every module of this folder is imported (and so registered) with the package: a new file needs no edit here.
"""
from pdmssd.registry import import_submodules

import_submodules(__name__, __path__)
from pdmssd.models.detectors.detector3d_template import Detector3DTemplate  # noqa: E402,F401  (public names)
from pdmssd.models.detectors.ia_ssd import IASSD  # noqa: E402,F401  (public names)
from pdmssd.models.detectors.pdm_ssd import PDMSSD  # noqa: E402,F401  (public names)
