"""Fusion and segmentation: spectra on LiDAR points, vegetation metrics, class probabilities, Eq. 4 density."""
