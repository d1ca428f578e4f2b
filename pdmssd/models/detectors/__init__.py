"""Detectors (registered in pdmssd.registry.DETECTORS at import)."""
import importlib.util

from pdmssd.models.detectors.detector3d_template import Detector3DTemplate  # noqa: F401
from pdmssd.models.detectors.ia_ssd import IASSD  # noqa: F401

# PDM-SSD lives in its own file (another owner); import it when present so its name is registered.
if importlib.util.find_spec('pdmssd.models.detectors.pdm_ssd') is not None:
    from pdmssd.models.detectors import pdm_ssd  # noqa: F401
