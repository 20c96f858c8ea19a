"""The project's core: errors, file I/O, the DPU's fixed-point arithmetic, the backend contract and the artifact
cache keys. Board-safe: numpy and OpenCV at most; every other folder may depend on it, it depends on none."""
