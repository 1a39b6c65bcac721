"""The paper, pure: model (1)-(3), reference (4), obstacles (6), backstepping (17)-(19), NMPC (8),
Algorithm 1 and the guidance step. No I/O, no clocks, nothing of ``mavguide.link`` or ``mavguide.app``."""
