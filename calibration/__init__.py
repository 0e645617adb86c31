"""Pure calibration math on arrays: camera and projector models, pattern codecs,
solvers and calibration files.

Imports numpy, scipy and cv2 only; never ``app``, ``ui`` or Qt.
"""
