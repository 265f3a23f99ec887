"""Emulators that let the real drivers run end to end against the virtual bench, no hardware."""
