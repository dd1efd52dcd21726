"""Scenario generator (``tta sim``): procedural field scenes with real spectra, a simulated
Hesai XT-32 and the robot's true motion, written as recordings with ground truth.

Modules: ``scene`` (Scene API, meshes, ray casting), ``park`` (the park layout), ``materials``
(MUUFL + PROSAIL spectra), ``lidar`` (XT-32), ``motion`` (track and poses), ``truth`` (density
grid, labels), ``scenarios`` (registry + recording), ``preview`` (top view picture); the camera
lives in ``camera`` and the calibration sequences in ``calibration``.
"""
