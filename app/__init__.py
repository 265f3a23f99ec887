"""fluxcal's application layer: the headless CLI, the calibration sequence, sessions, reports,
and the Qt desktop app (the only place where Qt is imported)."""
