"""pdmssd: PDM-SSD (Point Dilation Mechanism single-stage detector) and IA-SSD for LiDAR 3D detection."""
__version__ = "0.1.0"
