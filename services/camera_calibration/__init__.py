"""Camera calibration: raw CMS-V mosaic -> calibrated reflectance cube (service) and the offline
spectral / intrinsic / extrinsic calibrations (``tta calibrate``)."""
