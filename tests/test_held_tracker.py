"""The held link's tracker: a slower filter of the link angle for the hysteresis element of a
module whose link the constraint holds still, used only while the module is in contact.

Tier 1: the contact test and the tracker switch against hand-computed values; tier 2: the law
in the lockstep loop (config b, its joint2 told the plant's element), in contact and with
the contact lost, and its loop check.
"""
from __future__ import annotations

import math

import numpy as np
import pytest
from hdforce_sim.physics import Physics

from hdforce import loop_stability as ls
from hdforce.baseline import FreeSpaceBaseline
from hdforce.closed_loop import module_sample, simulate
from hdforce.config import Config, load_config
from hdforce.control_law import (
    CONTACT_ENTER,
    CONTACT_LEAVE,
    CONTACT_MAX_ERROR,
    CONTACT_MIN_TORQUE,
    JointModuleLaw,
    contact_update,
    has_held_tracker,
)
from hdforce.controller_gains import gains_for
from hdforce.estimator import HysteresisInput
from hdforce.nodes.graph import baseline_from_record

PERIOD = 1e-3


def _config(held_hz: float = 5.0) -> Config:
    """Config b with joint2 told the plant's hysteresis element (as a calibration would)."""
    return load_config("config/config_b.yaml").with_overrides({
        "nominal": {"joint2": {"harmonic_drive": {
            "hysteresis": {"torque": 0.8, "stiffness": 5.0e4}}}},
        "controller": {"estimator": {"held_tracker_hz": held_hz}}})


def test_contact_needs_a_still_link_and_the_estimate_near_the_desired_torque() -> None:
    assert (CONTACT_LEAVE, CONTACT_ENTER, CONTACT_MIN_TORQUE, CONTACT_MAX_ERROR) == \
        (0.4, 0.6, 0.5, 1e-3)
    tau_d, e = -3.7, 1e-5
    assert not contact_update(False, 0.59 * tau_d, tau_d, e)
    assert contact_update(False, 0.61 * tau_d, tau_d, e)
    assert contact_update(True, 0.41 * tau_d, tau_d, e)          # inside the band: stays
    assert not contact_update(True, 0.39 * tau_d, tau_d, e)
    assert not contact_update(False, -tau_d, tau_d, e)           # pushing the wrong way
    assert not contact_update(True, 0.3, 0.45, e)                # too small a desired torque
    assert not contact_update(True, math.nan, tau_d, e)
    assert not contact_update(True, tau_d, tau_d, 1.1e-3)        # the link moved off
    assert contact_update(True, tau_d, tau_d, -0.9e-3)


def test_the_switch_is_bumpless_and_the_held_tracker_is_quieter_on_a_still_link() -> None:
    cfg = _config()
    est = cfg.controller.estimator
    regular = HysteresisInput(est, 100.0, PERIOD)
    both = HysteresisInput(est, 100.0, PERIOD, held_tracker_hz=5.0)
    assert not regular.has_held_tracker and both.has_held_tracker
    assert len(regular.state) == 2 and len(both.state) == 4
    with pytest.raises(ValueError, match="no held-link tracker"):
        regular.select_held(True)
    regular.select_held(False)                  # selecting the regular one is always fine
    rng = np.random.default_rng(3)
    count = 2 * math.pi / 2 ** 20
    # The link swings for 1 s, then stands still (the trackers then differ by their lags).
    t = np.arange(3000) * PERIOD
    q_true = 0.05 * np.sin(2 * math.pi * 3.0 * np.minimum(t, 1.0))
    q = np.round((q_true + 2e-6 * rng.standard_normal(t.size)) / count) * count
    motor = 100.0 * q_true
    x_reg = np.empty(t.size)
    x_held = np.empty(t.size)
    for k in range(t.size):
        x_reg[k] = regular.update(float(motor[k]), float(q[k]))
        if k == 1000:
            q_fast, _, q_slow, _ = both.state
            assert abs(q_fast - q_slow) > 1e-3           # the slow one lags the swing
            before = x_held[k - 1]
            both.select_held(True)
            assert both.held
        x_held[k] = both.update(float(motor[k]), float(q[k]))
        if k == 1000:
            # no jump at the switch: the step is the held tracker's own, not the trackers'
            # difference of > 1 mrad
            assert abs(x_held[k] - before) < 0.1 * abs(q_fast - q_slow)
    still = slice(2000, None)          # the slow tracker settled on the still link
    tv = [float(np.abs(np.diff(x[still])).sum()) for x in (x_reg, x_held)]
    assert tv[1] < 0.35 * tv[0]             # 0.23 measured: 4.4x less total variation
    # The state round trip keeps the selection; reset returns to the regular tracker.
    s = both.state
    both.set_state(s)
    assert both.state == s and both.held
    both.reset()
    assert not both.held and all(math.isnan(v) for v in both.state)


def _run(cfg: Config, baseline: FreeSpaceBaseline, constrained: bool, seconds: float
         ) -> tuple[list[JointModuleLaw], list[bool], np.ndarray]:
    """The lockstep loop with force control on; per sample, joint2's tracker selection."""
    g = gains_for(cfg)
    laws = [JointModuleLaw(cfg, j, g, baseline) for j in cfg.joint_names]
    physics = Physics(cfg, constrained=constrained)
    held: list[bool] = []
    q = np.zeros((round(seconds / PERIOD), len(laws)))
    cmd = np.zeros(len(laws))
    try:
        for k in range(q.shape[0]):
            s = physics.sample()
            for i, law in enumerate(laws):
                cmd[i] = law.update(module_sample(s, i), PERIOD).motor_torque
            in_contact = laws[1].in_contact
            assert in_contact is not None
            held.append(in_contact)
            q[k] = physics.ground_truth().link_angle
            physics.set_motor_torques(cmd)
            physics.step()
    finally:
        physics.close()
    return laws, held, q


def test_the_law_holds_the_slow_tracker_in_contact_only() -> None:
    cfg = _config()
    assert has_held_tracker(cfg, "joint2") and not has_held_tracker(cfg, "joint1")
    assert not has_held_tracker(_config(0.0), "joint2")
    baseline = baseline_from_record(cfg, simulate(cfg, 4.0, constrained=False), "test")
    # The free-space (baseline) run's law has no held tracker at all.
    free_law = JointModuleLaw(cfg, "joint2", gains_for(cfg), None)
    assert free_law.estimator.hysteresis_input is not None
    assert not free_law.estimator.hysteresis_input.has_held_tracker
    laws, held, _ = _run(cfg, baseline, constrained=True, seconds=3.0)
    assert laws[0].estimator.hysteresis_input is None           # joint1: no element
    assert laws[0].in_contact is None and free_law.in_contact is None
    first = held.index(True)
    # in contact once the force has come up (the smooth start ramps it), and from then on
    assert 0.2 < first * PERIOD < 2.0 and all(held[first:])
    # Contact lost (the same force control, no surface): the regular tracker throughout.
    _, held_free, q = _run(cfg, baseline, constrained=False, seconds=2.0)
    assert not any(held_free)
    assert np.all(np.isfinite(q))


def test_loop_check_of_a_held_link_checks_micro_motion_in_contact_and_without() -> None:
    cfg = _config()
    g = gains_for(cfg)
    t0 = 6.0
    res = ls.analyze_module(cfg, "joint2", g, times=[t0], margins=False)
    assert ("nominal_micro", "locked") in res and ("plant_micro", "locked") in res
    # In contact, with the held tracker, the locked link's micro-motion loop is stable ...
    assert res[("nominal_micro", "locked")].stable and res[("plant_micro", "locked")].stable
    # ... and a free link's checks (contact lost) are those of the law without the option,
    # whose tracker the law is back on: the same numbers.
    plain = ls.analyze_module(_config(0.0), "joint2", g, times=[t0], margins=False)
    assert ("nominal_micro", "locked") not in plain
    for v in (("nominal_micro", "free"), ("plant_micro", "free"), ("nominal", "free")):
        a, b = res[v].points[0], plain[v].points[0]
        assert a.spectral_radius == pytest.approx(b.spectral_radius, rel=1e-9, abs=0.0)
    # joint1, which the constraint does not hold still, gets no extra check.
    assert not any(link == "locked" and src.endswith("_micro")
                   for src, link in ls.analyze_module(cfg, "joint1", g, times=[t0],
                                                      margins=False))
