"""ClockSync against a known autopilot→local mapping with realistic delays (jitter, poll quantisation)."""
import numpy as np
import pytest

from firmware_bridge.clock import ClockSync


def _stream(rate, offset, duration_local_s, hz_remote, rng, poll_s=0.033, mean_delay_s=0.004):
    """Remote stamps at hz_remote; their true local times; the times a 30 Hz loop reads them."""
    r = 5.0 + np.arange(0.0, duration_local_s * rate, 1.0 / hz_remote)
    l_true = offset + r / rate
    l_rx = np.ceil((l_true + rng.exponential(mean_delay_s, len(r))) / poll_s) * poll_s
    return r, l_true, l_rx


@pytest.mark.parametrize("rate", [1.0, 10.0, 0.5])
def test_lower_envelope_recovers_offset_and_rate(rate):
    rng = np.random.default_rng(1)
    r, l_true, l_rx = _stream(rate, 1234.5, 30.0, 100.0, rng)
    cs = ClockSync()
    verdicts = [cs.observe(a, b) for a, b in zip(r, l_rx)]
    # Delays average ~20 ms (poll period/2 + transport): an offset from the mean would be that far off.
    assert np.mean(l_rx - l_true) > 0.012
    assert verdicts.count("outlier") <= 0.01 * len(r)
    assert abs(cs.rate / rate - 1) < 2e-3
    err = np.asarray(cs.to_local(r[-1000:])) - l_true[-1000:]
    assert np.max(np.abs(err)) < 0.003
    # The inverse mapping agrees.
    assert np.allclose(cs.to_remote(cs.to_local(r[-5:])), r[-5:])


def test_planted_nonsense_timestamps_are_rejected_and_do_not_move_the_mapping():
    rng = np.random.default_rng(2)
    r, l_true, l_rx = _stream(1.0, 50.0, 20.0, 50.0, rng)
    planted = set(range(300, len(r), 37))
    r_bad = r.copy()
    for i in planted:
        r_bad[i] = r[i] + rng.choice([-1, 1]) * rng.uniform(30.0, 1e5)  # far past or far future
    cs = ClockSync()
    verdicts = [cs.observe(a, b) for a, b in zip(r_bad, l_rx)]
    flagged = {i for i, v in enumerate(verdicts) if v == "outlier"}
    assert flagged == planted
    assert cs.n_resets == 0
    assert np.max(np.abs(np.asarray(cs.to_local(r[-200:])) - l_true[-200:])) < 0.003


def test_reboot_is_detected_once_and_the_mapping_rebuilt():
    rng = np.random.default_rng(3)
    cs = ClockSync()
    l = np.arange(0, 30.0, 0.02)
    r = 100.0 + l  # autopilot up for 100 s when we start
    boot_i = 900  # at l = 18 s the autopilot restarts: its clock is 0 again at l = 18.5 s
    r[boot_i:] = l[boot_i:] - 18.5
    keep = r >= 0
    verdicts = []
    for a, b in zip(r[keep], l[keep] + rng.exponential(0.003, keep.sum())):
        verdicts.append(cs.observe(a, b))
    assert verdicts.count("reset") == 1
    assert cs.n_resets == 1
    assert abs(cs.to_local(5.0) - 23.5) < 0.005


def test_speedup_change_is_followed():
    cs = ClockSync()
    l1 = np.arange(0, 10, 0.01)
    r1 = 2.0 + l1  # real time
    l2 = np.arange(10, 20, 0.01)
    r2 = r1[-1] + 0.01 + (l2 - 10) * 5.0  # SITL speed-up set to 5
    for a, b in zip(np.r_[r1, r2], np.r_[l1, l2]):
        cs.observe(a, b)
    assert abs(cs.rate - 5.0) < 0.01
    assert abs(cs.to_local(r2[-1]) - l2[-1]) < 0.005


def test_bad_arguments_are_errors():
    with pytest.raises(ValueError):
        ClockSync(window_s=0)
    with pytest.raises(ValueError):
        ClockSync().to_local(1.0)  # nothing observed yet
