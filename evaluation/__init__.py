"""Matching, homography metrics, benchmarks and the demo (numpy/OpenCV; matplotlib where noted)."""
