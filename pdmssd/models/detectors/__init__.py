"""Detectors (registered in pdmssd.registry.DETECTORS at import)."""
from pdmssd.models.detectors.detector3d_template import Detector3DTemplate  # noqa: F401
from pdmssd.models.detectors.ia_ssd import IASSD  # noqa: F401
from pdmssd.models.detectors.pdm_ssd import PDMSSD  # noqa: F401
