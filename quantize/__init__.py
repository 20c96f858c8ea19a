"""Host-side quantisation: calibration data, amd-quark PTQ (XINT8), Vitis AI scripts, QAT."""
