"""Drive a bench with fluxcal's real drivers, from nothing but a bench file.

    fluxcal bench --write-bench-file bench.toml        # terminal 1: the emulated bench
    python docs/examples/drive_bench.py bench.toml     # terminal 2: this script

It sets coil currents over serial (Kepco BOP or tri-axis SCPI), reads the sensor's three
outputs through nidaqmx (here from the emulated NI gRPC Device Server) and prints what it saw.
On a real bench, point it at your own bench file.
"""

from __future__ import annotations

import sys

import numpy as np

from instruments.bench import open_bench, resolve_bench


def main(bench_file: str) -> None:
    config = resolve_bench(bench_file)
    with open_bench(config) as bench:  # closing it ramps the coils to zero and switches off
        print("DAQ: ", bench.daq.identify())
        print("coil:", bench.coil.identify())
        k = np.asarray(config.coil.constant_t_per_a)
        bench.daq.configure(rate_hz=config.daq.rate_hz, range_v="auto", expected_max_v=0.3)
        bench.daq.start()
        bench.coil.set_output(True)
        for field_t in ([0, 0, 0], [50e-6, 0, 0], [0, 50e-6, 0], [0, 0, 50e-6]):
            currents_a = np.asarray(field_t) / k
            bench.coil.ramp_to(currents_a)  # bounded slew; readback verified
            bench.clock.sleep(0.5)  # let the coil settle
            t_end = bench.clock.now() + 1.0
            blocks = []
            while not blocks or blocks[-1].t0_s < t_end:  # one second of fresh samples
                blocks.append(bench.daq.read())
            v = np.concatenate([b.data_v for b in blocks[-10:]], axis=1).mean(axis=1)
            readback = bench.coil.read_currents()
            print(
                f"B = {np.asarray(field_t) * 1e6} uT  I = {np.round(readback, 4)} A  "
                f"V = {np.round(v * 1e3, 3)} mV"
            )
        bench.daq.stop()


if __name__ == "__main__":
    main(sys.argv[1] if len(sys.argv) > 1 else "bench.toml")
