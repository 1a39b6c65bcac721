"""Hot paths of a 50 Hz tick made cheaper (issue 22) give the numbers they gave before."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

from mavguide.config import ReferenceConfig
from mavguide.control.reference import Reference

PATHS = [ReferenceConfig(),
         ReferenceConfig(path="figure8", center_m=(0.5, -1.0, 2.0), radius_m=(1.5, 0.8), speed=0.3),
         ReferenceConfig(path="sinusoid", speed=0.4)]


@pytest.mark.parametrize("cfg", PATHS, ids=lambda c: c.path)
def test_reference_at_is_the_generic_casadi_call(cfg: ReferenceConfig) -> None:
    ref = Reference(cfg)
    rng = np.random.default_rng(1)
    for t in rng.uniform(-2.0, 60.0, 50):
        for offset in ((0.0, 0.0, 0.0), tuple(rng.uniform(-3, 3, 3)), rng.uniform(-3, 3, 3)):
            for timing in (None, (float(rng.uniform(0.1, 0.5)), float(rng.uniform(-1, 1)))):
                speed, phase = ref.timing if timing is None else timing
                xr, acc = ref._fn(t, ca.DM(np.asarray(offset, float)), speed, phase)
                got_x, got_a = ref.at(float(t), offset, timing)
                np.testing.assert_array_equal(got_x, np.asarray(xr).ravel())
                np.testing.assert_array_equal(got_a, np.asarray(acc).ravel())
                assert got_x.shape == (8,)
                assert got_a.shape == (4,)
