"""Headless pictures (matplotlib, Agg canvas, PNG): BEV, camera image with projected boxes, and the PDM-SSD
detection-results figure (dilated coverage, GT heatmap, predicted heatmap). The optional Open3D viewer lives in
:mod:`pdmssd.vis.open3d_viewer` and is never imported here.
"""
from pdmssd.vis.bev import draw_bev, save_bev_png
from pdmssd.vis.image import draw_image_boxes, read_image, save_image_png
from pdmssd.vis.pdm_figure import pdm_maps_from_batch, save_pdm_figure
from pdmssd.vis.pictures import save_frame_pictures

__all__ = ['draw_bev', 'save_bev_png', 'draw_image_boxes', 'read_image', 'save_image_png', 'pdm_maps_from_batch',
           'save_pdm_figure', 'save_frame_pictures']
