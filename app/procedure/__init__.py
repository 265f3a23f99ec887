"""The calibration sequence: steps, progress, abort and safe shutdown. No Qt here.

``config`` holds the procedure file, ``recording`` what each step measured, ``sequence`` drives
the bench through the steps, ``analysis`` turns recordings into the calibration, and ``session``
keeps every raw sample on disk.
"""
