"""Real instrument drivers: the NI-DAQmx DAQ and the serial coil supplies, behind the Protocols."""
