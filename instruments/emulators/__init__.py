"""Emulators that let the real drivers run end to end against the virtual bench, no hardware.

- ``scpi_servers``: Kepco BOP, tri-axis supply and bench turntable emulators on a pty or a
  loopback TCP port (``serve_coil``, ``serve_turntable``), with the serial link faults.
- ``nidaq_grpc``: an emulated NI gRPC Device Server for the nidaqmx driver.
"""
