"""Real drivers: coil supplies and the motorised turntable over pyserial links, the NI DAQ.

Each driver takes an open link (``instruments.drivers.scpi.open_link`` wraps
``serial.serial_for_url``, so /dev/ttyUSB0, COM3, a pty path and socket://host:port all work)
and implements a Protocol of ``instruments.interfaces``. Nothing here opens hardware at import.

- ``kepco.KepcoBopSupply``: three Kepco BOPs (one per axis) as a ``CoilSupply``.
- ``triaxis.TriaxisSupply``: one three-channel SCPI coil driver as a ``CoilSupply``.
- ``turntable.BenchTurntable``: the bench's motorised stage; ``turntable.ManualTurntable``: the
  operator, asked through a prompt the GUI or CLI supplies.
"""
