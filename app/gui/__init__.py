"""The lab's controls, status line, camera images, tables and live plots, in Viser's GUI
(:class:`LabGui`, ``app.gui.panel``)."""

from app.gui.panel import LabGui

__all__ = ["LabGui"]
