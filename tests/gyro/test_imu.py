"""ImuBuffer: integration accuracy against an analytic trajectory, and robustness: every
malformed input is counted, never raised."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from service.arrays import F64
from service.gyro.imu import (
    DropReason,
    ImuBatch,
    ImuBuffer,
    ImuBufferConfig,
    _lowpass_taps,
    _quat_mul,
    lowpass_reach_s,
)
from service.gyro.synthetic import RigSpec, SyntheticRig


def _clean_rig() -> SyntheticRig:
    return SyntheticRig(RigSpec(gyro_noise_density=0.0, bias_walk=0.0, duration_s=3.0))


@pytest.mark.parametrize("cubic", [True, False])
def test_integration_matches_analytic_trajectory(cubic: bool) -> None:
    rig = _clean_rig()
    cam = rig.spec.camera
    buf = ImuBuffer(ImuBufferConfig(retention_s=100.0, cubic=cubic))
    buf.push(rig.all_imu())
    t_ref = 1.3
    ts = np.linspace(1.3, 1.6, 61)
    g = buf.orientations(ts, cam.bias, t_ref)
    assert g is not None
    # R_wg = R_wc R_cg (gyro axes -> world); G = R_wg(t_ref)^-1 R_wg(t)
    r_g = rig.orientation(ts) * cam.r_cg
    truth = (rig.orientation(np.array([t_ref])) * cam.r_cg).inv() * r_g
    err = (truth.inv() * g).magnitude().max()
    # Tolerances from the quadrature errors of the rate, with |w^(n)| <= sum A (2 pi f)^(n+1)
    # over the vibration components (the slow motion adds < 1 %), x 1.5:
    # trapezoid (linear rate): h^2 / 12 (w'(b) - w'(a));
    # cubic with central-difference slopes: h^4 / 72 (w^(3)(b) - w^(3)(a)).
    h = 1.0 / rig.spec.gyro_rate_hz

    def bound(order: int) -> float:
        vib = rig.spec.vibration
        return sum(math.radians(a) * (2 * math.pi * f) ** (order + 1) for f, a in vib)

    tol = 1.5 * (h**4 / 72.0 * 2.0 * bound(3) if cubic else h**2 / 12.0 * 2.0 * bound(1))
    assert err < tol, (err, tol)


def test_coning_term_exact_for_linear_rate() -> None:
    a, b = np.array([3.0, -1.0, 2.0]), np.array([-20.0, 30.0, 10.0])
    big_t = 0.05
    buf = ImuBuffer(ImuBufferConfig(max_gap_s=1.0))
    ts = np.array([0.0, big_t])
    buf.push(ImuBatch(ts, a + np.outer(ts, b)))
    got = buf.rotation_between(0.0, big_t, np.zeros(3))
    # fine midpoint integration as the reference
    n = 20000
    h = big_t / n
    mids = (np.arange(n) + 0.5) * h
    ref = Rotation.identity()
    for inc in Rotation.from_rotvec((a + np.outer(mids, b)) * h):
        ref = ref * inc
    assert got is not None
    # without the coning term the error is |h^2/12 w0 x w1| = 1.3e-3 rad here
    assert (ref.inv() * got).magnitude() < 2e-5


def test_malformed_inputs_are_counted_never_raised() -> None:
    buf = ImuBuffer(ImuBufferConfig(max_gap_s=0.02, retention_s=5.0, rebase_after=5))
    t = 100.0 + np.arange(50) * 0.005
    g = np.zeros((50, 3))
    rep = buf.push(ImuBatch(t, g))
    assert rep.accepted == 50
    # out of order within the batch and against the buffer (merged), duplicates, NaN
    t2 = np.array([100.27, 100.255, 100.26, 100.26, np.nan, 100.265, 100.2451])
    g2 = np.zeros((7, 3))
    g2[5] = [np.inf, 0.0, 0.0]
    rep = buf.push(ImuBatch(t2, g2))
    assert rep.dropped[DropReason.NON_FINITE] == 2
    assert rep.dropped[DropReason.DUPLICATE] == 1
    assert rep.reordered >= 1
    assert np.all(np.diff(buf.times) > 0)
    # late: before the committed watermark
    buf.commit(100.2)
    rep = buf.push(ImuBatch(np.array([100.1]), np.zeros((1, 3))))
    assert rep.dropped[DropReason.LATE] == 1
    # absurd: negative, huge, saturated rate, a lone jump ahead
    rates = np.zeros((4, 3))
    rates[2, 0] = 1e3
    rep = buf.push(ImuBatch(np.array([-1.0, 1e15, 100.3, 4000.0]), rates))
    assert rep.dropped[DropReason.ABSURD_TIME] == 2
    assert rep.dropped[DropReason.OUT_OF_RANGE] == 1
    # a gap is reported and integration refuses to cross it
    rep = buf.push(ImuBatch(np.array([100.5, 100.505]), np.zeros((2, 3))))
    assert rep.gaps and buf.orientations(np.array([100.4]), np.zeros(3), 100.2) is None
    # bad shapes, wrong types
    assert buf.push(ImuBatch(np.arange(3.0), np.zeros((2, 3)))).dropped[DropReason.BAD_SHAPE] == 3
    assert buf.push(ImuBatch(np.arange(3.0), np.zeros((3, 2)))).accepted == 0
    assert buf.push("garbage").accepted == 0  # type: ignore[arg-type]
    assert buf.push(ImuBatch(np.zeros(0), np.zeros((0, 3)))).accepted == 0
    c = buf.counters
    assert c.dropped[DropReason.NON_FINITE] == 2 and c.gaps >= 1
    # every received sample is accounted for (the lone jump candidate, 4000 s, was dropped
    # as absurd when the old clock's samples resumed)
    assert c.received == c.accepted + sum(c.dropped.values())
    assert c.dropped[DropReason.ABSURD_TIME] == 3


def test_clock_jump_rebases_after_consistent_run() -> None:
    buf = ImuBuffer(ImuBufferConfig(rebase_after=10, max_jump_s=1.0))
    buf.push(ImuBatch(np.arange(20) * 0.005, np.zeros((20, 3))))
    # one lone sample ahead is held as a candidate, then dropped when the old clock resumes
    buf.push(ImuBatch(np.array([500.0]), np.zeros((1, 3))))
    buf.push(ImuBatch(np.array([0.1]), np.zeros((1, 3))))
    assert buf.counters.dropped[DropReason.ABSURD_TIME] == 1
    # a consistent run on a new clock (IMU reboot) restarts the buffer
    rep = buf.push(ImuBatch(1000.0 + np.arange(12) * 0.005, np.zeros((12, 3))))
    assert rep.clock_reset and buf.counters.clock_resets == 1
    span = buf.span
    assert span is not None and span[0] >= 1000.0


def test_a_clock_reset_forgets_the_old_clock_and_accepts_an_earlier_one() -> None:
    buf = ImuBuffer(ImuBufferConfig(max_jump_s=1.0))
    buf.push(ImuBatch(100.0 + np.arange(400) * 0.005, np.zeros((400, 3))))
    buf.push(ImuBatch(np.array([500.0]), np.zeros((1, 3))))  # a jump candidate, pending
    # before the reset, an earlier clock is refused: more than the retention behind
    assert buf.push(ImuBatch(np.arange(10) * 0.005, np.zeros((10, 3)))).accepted == 0
    buf.reset_clock()
    assert len(buf) == 0 and buf.counters.clock_resets == 1
    rep = buf.push(ImuBatch(np.arange(10) * 0.005, np.zeros((10, 3))))
    assert rep.accepted == 10 and buf.span == (0.0, 0.045)
    # the candidate of the old clock is gone with it: no rebase onto 500 s later
    buf.push(ImuBatch(0.05 + np.arange(60) * 0.005, np.zeros((60, 3))))
    span = buf.span
    assert span is not None and span[1] < 1.0 and buf.counters.clock_resets == 1


def test_empty_buffer_answers_none() -> None:
    buf = ImuBuffer()
    assert buf.orientations(np.array([1.0]), np.zeros(3), 1.0) is None
    assert buf.gyro_at(np.array([1.0])) is None
    assert not buf.covers(0.0, 1.0)
    assert buf.span is None


def test_times_exactly_on_the_first_or_last_sample_are_covered() -> None:
    """A frame whose rows lie just past the newest sample is clamped onto it (the
    extrapolation allowance): every query time then equals the last sample's. That
    interval has one end only; it raised (the max of an empty diff) and stopped the frame."""
    t = np.arange(10) * 0.005
    buf = ImuBuffer(ImuBufferConfig(retention_s=100.0))
    buf.push(ImuBatch(t, np.tile([0.1, 0.0, 0.0], (10, 1))))
    bias = np.zeros(3)
    for edge in (t[0], t[-1]):
        assert buf.covers(edge, edge)
        g = buf.orientations(np.array([edge, edge]), bias, float(edge))
        assert g is not None and np.allclose(g.magnitude(), 0.0)
    g = buf.orientations(np.array([t[-1]]), bias, float(t[0]))
    assert g is not None and math.isclose(g.magnitude()[0], 0.1 * (t[-1] - t[0]), rel_tol=1e-9)


def test_retention_prunes_old_samples() -> None:
    buf = ImuBuffer(ImuBufferConfig(retention_s=1.0))
    buf.push(ImuBatch(np.arange(1000) * 0.005, np.zeros((1000, 3))))
    span = buf.span
    assert span is not None and span[1] - span[0] <= 1.0 + 0.005
    assert buf.counters.pruned > 0


_values = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True, width=64),
    st.floats(min_value=-1e3, max_value=1e3),
)


@settings(max_examples=60, deadline=None, derandomize=True)
@given(
    batches=st.lists(
        st.tuples(
            st.lists(st.one_of(_values, st.floats(min_value=99.0, max_value=101.0)), max_size=12),
            st.lists(st.lists(_values, min_size=2, max_size=4), max_size=12),
        ),
        max_size=8,
    )
)
def test_fuzzed_batches_never_raise(batches: list[tuple[list[float], list[list[float]]]]) -> None:
    buf = ImuBuffer(ImuBufferConfig(rebase_after=3, retention_s=1.0))
    for t, g in batches:
        try:
            gyro = np.array(g, dtype=np.float64)
        except ValueError:  # ragged rows: pass them through as an object array
            gyro = np.array(g, dtype=object)
        buf.push(ImuBatch(np.array(t, dtype=np.float64), gyro))
        times = buf.times
        assert np.all(np.isfinite(times)) and np.all(np.diff(times) > 0)
        buf.orientations(np.array([100.0, 100.5]), np.zeros(3), 100.2)
    c = buf.counters
    assert c.received >= c.accepted + sum(c.dropped.values())


BAND_S = 0.005
"""The rows' rotation across 5 ms (a band of a 30 ms readout; two gyro samples at 400 Hz):
what the image's row bands cannot fit (they take the smooth part across the frame)."""


def _band_rotation_errors(buf: ImuBuffer, rig: SyntheticRig, lowpass_hz: float) -> F64:
    """(n,) error (rad) of the rotation across :data:`BAND_S`, G(t0)^-1 G(t0 + BAND_S), at
    400 start times, against the rig's truth."""
    cam = rig.spec.camera
    starts = np.linspace(0.6, 2.2, 400)
    errs = []
    for t0 in starts:
        g = buf.orientations(np.array([t0 + BAND_S]), cam.bias, float(t0), lowpass_hz)
        assert g is not None
        r = rig.orientation(np.array([t0, t0 + BAND_S])) * cam.r_cg
        truth = r[0].inv() * r[1]
        errs.append((truth.inv() * g[0]).magnitude())
    return np.asarray(errs)


def test_lowpass_keeps_the_vibration_and_removes_white_noise() -> None:
    """The gyro low-pass at 30 Hz over the rig's 9-17.5 Hz vibration: on a clean gyro it
    costs at most what its frequency response says (a component of amplitude A at f errs
    across a window T by at most |1 - H(f)| A 2 pi f T, x 1.5); on the vibrating-mount
    gyro's noise (4e-3 rad/s/sqrt(Hz)) the rotation across a band errs at most 0.7 x as
    much as unfiltered (a 30 Hz band out of 200 leaves about sqrt(30 / 200) = 0.39 of the
    white noise; over a whole 30 ms readout the integral is itself a low-pass, with its
    first zero at 33 Hz, and the filter gains little there: the image's bands fit that)."""
    cutoff = 30.0
    clean = _clean_rig()
    buf = ImuBuffer(ImuBufferConfig(retention_s=100.0))
    buf.push(clean.all_imu())
    taps = _lowpass_taps(cutoff, clean.spec.gyro_rate_hz)
    assert taps is not None and abs(taps.sum() - 1.0) < 1e-9
    lags = (np.arange(taps.shape[0]) - taps.shape[0] // 2) / clean.spec.gyro_rate_hz

    def gain(f: float) -> float:  # the zero-phase response (the taps are centred)
        return float(np.sum(taps * np.cos(2.0 * math.pi * f * lags)))

    tol = 1.5 * sum(
        abs(1.0 - gain(f)) * math.radians(a) * 2.0 * math.pi * f * BAND_S
        for f, a in clean.spec.vibration
    )
    assert _band_rotation_errors(buf, clean, cutoff).max() < tol
    assert _band_rotation_errors(buf, clean, 0.0).max() < 1e-5  # unfiltered: the quadrature

    noisy = SyntheticRig(RigSpec(gyro_noise_density=4e-3, bias_walk=0.0, duration_s=3.0))
    buf = ImuBuffer(ImuBufferConfig(retention_s=100.0))
    buf.push(noisy.all_imu())
    raw = float(np.sqrt(np.mean(_band_rotation_errors(buf, noisy, 0.0) ** 2)))
    low = float(np.sqrt(np.mean(_band_rotation_errors(buf, noisy, cutoff) ** 2)))
    assert low < 0.7 * raw, (low, raw)  # 0.54 measured


def test_lowpass_never_reads_across_a_gap_and_keeps_a_constant_rate_at_the_ends() -> None:
    """A zero rate, a gap, then 1 rad/s about z: the filtered rates before the gap stay
    zero; up to the newest sample (where half the taps fall outside) a constant rate is
    kept exactly (the taps left are renormalised)."""
    ts = np.concatenate([np.arange(0.0, 1.0, 0.0025), np.arange(1.1, 2.0, 0.0025)])
    rates = np.zeros((ts.shape[0], 3))
    rates[ts > 1.05, 2] = 1.0
    buf = ImuBuffer(ImuBufferConfig(retention_s=100.0, max_gap_s=0.05))
    buf.push(ImuBatch(ts, rates))
    before = buf.orientations(np.array([0.9975]), np.zeros(3), 0.5, 30.0)
    assert before is not None and before[0].magnitude() < 1e-12
    last = float(ts[-1])
    after = buf.orientations(np.array([last]), np.zeros(3), 1.2, 30.0)
    assert after is not None
    assert abs(after[0].as_rotvec()[2] - (last - 1.2)) < 1e-9
    assert buf.orientations(np.array([1.05]), np.zeros(3), 0.5, 30.0) is None  # the gap


def test_lowpass_off_above_the_band() -> None:
    """A cutoff at or above 0.45 x the sample rate has nothing to remove: rates as read."""
    assert _lowpass_taps(180.0, 400.0) is None
    assert lowpass_reach_s(0.0) == 0.0
    assert lowpass_reach_s(30.0) == pytest.approx(0.05)


@pytest.mark.parametrize("density", [2.4e-4, 4e-3])
def test_noise_variance_measures_the_white_noise_under_motion(density: float) -> None:
    """The rig's vibration (up to 0.25 deg at 9 Hz, 20x the consumer gyro's noise in the
    samples) drops out of the fourth differences: the density comes back within 5 % over
    3 s (3600 differences), and a window with too few samples, or across a gap, answers
    None."""
    rig = SyntheticRig(RigSpec(gyro_noise_density=density, duration_s=3.0))
    buf = ImuBuffer(ImuBufferConfig(retention_s=100.0))
    buf.push(rig.all_imu())
    lo, hi = buf.span or (0.0, 0.0)
    got = buf.noise_variance(lo, hi)
    assert got is not None
    var, n = got
    assert n > 3000
    assert math.sqrt(var) == pytest.approx(density, rel=0.05)
    assert buf.noise_variance(lo, lo + 0.01) is None  # 4 samples
    gap = ImuBuffer(ImuBufferConfig(retention_s=100.0, max_gap_s=0.05))
    keep = (rig.gyro_t < 2.0) | (rig.gyro_t > 2.1)
    gap.push(ImuBatch(rig.gyro_t[keep], rig.gyro[keep]))
    assert gap.noise_variance(1.9, 2.2) is None
    both = gap.noise_variance(lo, 1.99)
    assert both is not None and math.sqrt(both[0]) == pytest.approx(density, rel=0.08)


def test_the_scans_quaternion_product_is_scipys_composition() -> None:
    """``_quat_mul`` (the integration's scan without a Rotation per step) composes as
    ``Rotation.__mul__``: q first, then p; the same rotation to rounding."""
    p, q = Rotation.random(50, random_state=1), Rotation.random(50, random_state=2)
    got = Rotation.from_quat(_quat_mul(p.as_quat(), q.as_quat()))
    assert np.max((got.inv() * (p * q)).magnitude()) < 1e-14
    v = np.array([0.3, -1.0, 2.0])
    assert np.allclose(got.apply(v), p.apply(q.apply(v)), atol=1e-12)
