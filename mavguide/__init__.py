"""mavguide: NMPC offboard guidance for multicopters over MAVLink (the paper's method).

Pure maths (model, reference, obstacles, backstepping, nmpc, horizon, guidance) is kept
apart from I/O (mavlink_io, service, recorder, cli).
"""

__version__ = "0.1.0"
