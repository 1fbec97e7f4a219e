"""Real-data preprocessing: RGBD recordings -> clouds, segmentation, 3D tracks -> dataset store.

numpy + OpenCV only; this package never imports jax.
"""
