"""Necks between the point backbone and the head (PDM-SSD's Point Dilation Mechanism)."""
from pdmssd.models.necks.pdm_neck import PDM_MODES, PDMNeck  # noqa: F401
