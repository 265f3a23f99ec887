"""fluxcal's instruments: the bench's DAQ, coil supply and turntable behind typing.Protocol
interfaces (``instruments.interfaces``), their real drivers, a physics-true virtual bench and the
emulators that let the real drivers run end to end with no hardware. No Qt here.
"""
