"""mavguide: NMPC offboard guidance for multicopters over MAVLink (the paper's method).

``mavguide.control`` is the paper, pure (model, reference, obstacles, backstepping, nmpc, horizon,
guidance); ``mavguide.link`` is MAVLink, pure (codec, frames, companion); ``mavguide.app`` is the
only I/O (service, recorder, cli, check, bench); ``mavguide.config`` the schema. The bundled
simulator is the separate package ``mavguide_sim``.
"""

__version__ = "0.1.0"
