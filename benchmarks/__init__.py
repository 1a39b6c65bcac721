"""Benchmarks of mavguide (solve time, loop latency); run as scripts, never as tests."""
