"""Shared test helpers.

``realtime_host`` decides, from the machine's speed now, whether the tests that judge a live
1 kHz graph's timing can mean anything here. Machines of this kind differ about 2.7 times in
speed, and one machine slows down when its host is busy; the realtime MPC graph needs about
0.9 core of 2 at the speed this project is budgeted for, so on a machine more than 1.6 times
slower it has no headroom left and misses deadlines for the machine's sake, not the graph's.
The speed is measured the way `flexmpc bench` does (median of compiled plant steps), right
before the tests that need it; the tests are then skipped with the measured figure as the
reason, never passed.
"""
from __future__ import annotations

import time

import numpy as np
import pytest

#: plant step median [us] of the machine this project's realtime budget is measured on, at
#: the default accuracy (four Pade sub-steps, both vibration outputs; docs/performance.md),
#: and the slowdown beyond which a 1 kHz graph has no headroom
REFERENCE_STEP_US = 37.0
MAX_SLOWDOWN = 1.6


def plant_step_us(n: int = 400) -> float:
    """Median wall time of one compiled plant step here and now [us]."""
    from flexmpc_ros.model.plant import PlantEmulator

    plant = PlantEmulator()
    plant.step(1.0, 1e-3)
    times = np.empty(n)
    for k in range(n):
        t0 = time.perf_counter()
        plant.step(0.0, 1e-3)
        times[k] = time.perf_counter() - t0
    return float(np.median(times)) * 1e6


@pytest.fixture(scope="module")
def realtime_host():
    """Skip the requesting tests where the machine is too slow now for a 1 kHz graph."""
    us = plant_step_us()
    if us > MAX_SLOWDOWN * REFERENCE_STEP_US:
        pytest.skip(f"this machine is {us / REFERENCE_STEP_US:.1f} times slower than the one "
                    f"the realtime budget is set for (plant step {us:.0f} us against "
                    f"{REFERENCE_STEP_US:.0f} us): a 1 kHz graph's timing is not judged here")
    return us


@pytest.fixture
def ctx(request):
    """An rclpy context of its own on the domain id the test module names in
    ``RCLPY_DOMAIN_ID`` (each module its own, so that modules never see each other's nodes);
    shut down after the test."""
    import rclpy
    import rclpy.signals

    c = rclpy.Context()
    rclpy.init(context=c, domain_id=request.module.RCLPY_DOMAIN_ID,
               signal_handler_options=rclpy.signals.SignalHandlerOptions.NO)
    yield c
    rclpy.try_shutdown(context=c)
