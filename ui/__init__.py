"""Everything PySide6 / pyqtgraph: the step flow, live panel, projector window and
workers (built in the GUI issue). Imports ``app`` and ``calibration``; nothing imports ``ui``."""
