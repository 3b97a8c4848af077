"""The default engine through what hovering drones go through, on the simulator's exact
ground truth (``service.evaluation.stress.score_clip``: error on observable frames).

Each test pairs the bound it asserts with the mechanism that earns it, and where cheap
shows that switching the mechanism off breaks the bound (so the test can fail):
re-acquisition after a strong gust (multi-hypothesis registration, strong registrations
trusted over the trajectory), parallax (per-corner residual bias), light (photometric
normalisation), the camera model (lens), texture-poor ground (direct ECC fallback).
"""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from service.engine import EngineConfig, Method, Stabilizer
from service.evaluation.clips import Source
from service.evaluation.stress import ClipScore, score_clip
from service.quality.registration import grid_points
from service.sim import SceneConfig, SyntheticClip
from tests.fixtures import CapturedTracker, camera_of, texture_poor_scene

COMBI_CONFIG = EngineConfig(method=Method.COMBI_PER)

COMBI, REGLPOS = Method.COMBI_PER, Method.REGLPOS_PER


def _source(cfg: SceneConfig, name: str = "clip") -> Source:
    clip = SyntheticClip(cfg)
    return Source(name, "synthetic", cfg.width, cfg.height, cfg.fps, cfg.n_frames, clip=clip)


def _scores(
    cfg: SceneConfig,
    methods: tuple[Method, ...] = (COMBI, REGLPOS),
    camera: bool = True,
    **engine: object,
) -> dict[str, ClipScore]:
    """Scores on the clip's ground truth; ``camera``: the engines get the clip's camera
    model (as an operator enters it), False: the default pinhole."""
    config = EngineConfig.model_validate(engine) if engine else None
    return {s.method: s for s in score_clip(_source(cfg), methods, camera=camera, engine=config)}


def test_a_strong_gust_never_loses_the_reference() -> None:
    """The failure seen on harder clips: a 150 px tilt gust with a 0.5 s time constant,
    a yaw turn, an altitude change, blanks and an occluder. Before the fix combi-per went
    to coasting at the gust and never re-locked (117 px mean on this clip)."""
    cfg = SceneConfig.windy_hard(seed=1, n_frames=250, gust_tilt_px=150.0)
    s = _scores(cfg)
    combi, reg = s["combi-per"], s["reglpos-per"]
    assert combi.mean_px <= 0.5, combi
    assert combi.mean_px <= reg.mean_px + 0.05, (combi, reg)
    # locked on every frame with visible ground but for a few around the blanks
    assert combi.lock_share >= 0.9 * combi.observable / combi.frames, combi


def test_relocks_within_a_few_frames_whatever_the_trajectory_state() -> None:
    w, h = 640, 360
    clip = SyntheticClip(SceneConfig.windy(width=w, height=h, n_frames=90, seed=5, n_cars=20))
    pts = grid_points(w, h)
    stab = Stabilizer(EngineConfig(method=COMBI))
    stab.process(clip.frame(0), render=False)
    stab._short = CapturedTracker(stab._short, range(30, 40), 70.0)  # type: ignore[assignment]
    errors = []
    rejected = []
    for i in range(1, len(clip)):
        res = stab.process(clip.frame(i), render=False)
        err = np.linalg.norm(res.map_points(pts) - clip.true_points(i, pts), axis=1)
        errors.append(float(err.mean()))
        rejected.append(stab.counters.rejected_motions)
    # the sustained fault passes the inertia check after its first frame: the trajectory
    # (and the filter's prior) really is 150 px/frame off for nine frames ...
    assert rejected[39] - rejected[29] <= 2
    # ... and the strong registrations carry the output through it and after it
    assert max(errors) <= 0.5, max(errors)
    assert stab.lock.value == "locked"


def test_relocks_on_the_first_frame_after_a_blank_during_a_fast_gust(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """Blank frames at a gust's peak (sweep clip s13: gust, yaw turn, altitude, blanks,
    occluders): the trajectory breaks, the camera moves by more than the gate while nothing
    is seen, and every registration started from a pose (prediction, last accepted,
    reference) is weak. The pose-free hypothesis (ORB against the reference) seeds KLT, so
    the first visible frame is registered again, whether loose registrations (a minority
    of the tracks, or a spread fit) count or not (``loss.min_ratio`` 0 and
    ``loss.max_spread_px`` 100: as before they were introduced). Without it the view
    stayed ~80 px off for 30 frames (16.9 px mean, 44 px max on this clip)."""
    from service.engine.estimators import RegistrationEstimator
    from service.evaluation.stress import sweep_source
    from service.sim.sweep import stress_sweep

    item = stress_sweep(50, 0, 640, 360, 4.0)[13]
    assert {"gust", "blank"} <= set(item.disturbances)
    loss = COMBI_CONFIG.loss.model_copy(update={"min_ratio": 0.0, "max_spread_px": 100.0})
    loose = COMBI_CONFIG.model_copy(update={"loss": loss})
    for engine in (COMBI_CONFIG, loose):
        (score,) = score_clip(sweep_source(item), (COMBI,), engine=engine)
        assert score.max_px <= 0.5 and score.mean_px <= 0.05, score
    monkeypatch.setattr(RegistrationEstimator, "global_guess", lambda self, img: None)
    for engine in (COMBI_CONFIG, loose):
        (without,) = score_clip(sweep_source(item), (COMBI,), engine=engine)
        assert without.max_px > 10.0, without  # the mechanism is what holds the bound


def test_roofs_do_not_pull_the_registration() -> None:
    """Roofs 10-40 m high over a quarter of the view while the camera is pushed around:
    their parallax would bias the fit; the per-corner residual bias leaves them out."""
    cfg = SceneConfig.rooftops(
        width=640, height=360, n_frames=150, seed=38, gusts=1, gust_tilt_px=60.0, gust_s=0.6
    )
    with_rejection = _scores(cfg, (COMBI,))["combi-per"]
    assert abs(with_rejection.drift_px_per_min) <= 0.2, with_rejection
    assert with_rejection.mean_px <= 0.15, with_rejection
    without = _scores(cfg, (COMBI,), tracker={"parallax_px": 0.0})["combi-per"]
    assert without.mean_px > with_rejection.mean_px, (without, with_rejection)


def test_registration_holds_through_illumination_swings_shadows_and_exposure_steps() -> None:
    cfg = SceneConfig.calm(
        width=640,
        height=360,
        n_frames=150,
        seed=33,
        illumination_swing=0.29,
        illumination_period_s=2.6,
        cloud_shadow=0.39,
        cloud_speed_mps=12.9,
        exposure_steps=2,
    )
    normalised = _scores(cfg, (COMBI,))["combi-per"]
    assert normalised.mean_px <= 0.1, normalised
    assert normalised.max_px <= 0.3, normalised
    raw = _scores(cfg, (COMBI,), tracker={"photometric": False})["combi-per"]
    assert raw.mean_px > 2 * normalised.mean_px, (raw, normalised)


def test_lens_distortion_with_the_camera_model_given() -> None:
    cfg = SceneConfig.barrel(width=640, height=360, n_frames=80, seed=4)
    with_model = _scores(cfg, (COMBI,))["combi-per"]  # the clip's own camera model
    assert with_model.mean_px <= 0.3, with_model  # the target
    without = _scores(cfg, (COMBI,), camera=False)["combi-per"]
    assert without.mean_px > 1.0, without  # the undistorted view is not a homography of it


def test_a_camera_model_given_at_another_frame_size_is_scaled_to_the_frames() -> None:
    """The lens clip's camera model entered at twice its frame size, with that ``size``
    (a profile of the camera's full-size stream, as lens profiles carry their calibration
    size): scaled to the 640x360 frames, it is the model at their size (K to 1e-9 about
    pixel centres, the engine's warps to 1e-6 px) and recovers the ground truth; the same
    numbers without their size are a wrong focal length and principal point."""
    cfg = SceneConfig.barrel(width=640, height=360, n_frames=60, seed=4)
    clip = SyntheticClip(cfg)
    own = camera_of(clip)
    assert own.focal_px is not None and own.cx is not None and own.cy is not None
    big = own.model_copy(
        update={
            "focal_px": own.focal_px * 2.0,
            "cx": (own.cx + 0.5) * 2.0 - 0.5,
            "cy": (own.cy + 0.5) * 2.0 - 0.5,
            "size": (1280, 720),
        }
    )
    assert np.allclose(big.matrix(640, 360), own.matrix(640, 360), atol=1e-9, rtol=0.0)
    assert big.at(1280, 720) is big and big.at(640, 360).size == (640, 360)
    engines = [Stabilizer(EngineConfig(camera=c)) for c in (own, big)]
    for i in range(12):
        frame = clip.frame(i)
        a, b = (e.process(frame, render=False).warp for e in engines)
        assert np.allclose(a, b, atol=1e-6, rtol=0.0), i
    scaled = score_clip(_source(cfg), (COMBI,), camera=False, engine=EngineConfig(camera=big))
    assert scaled[0].mean_px <= 0.3, scaled[0]
    unsized = big.model_copy(update={"size": None})
    wrong = score_clip(_source(cfg), (COMBI,), camera=False, engine=EngineConfig(camera=unsized))
    assert wrong[0].mean_px > 1.0, wrong[0]


def test_the_rendered_output_is_the_undistorted_reference_view() -> None:
    cfg = SceneConfig.barrel(width=640, height=360, n_frames=30, seed=4, n_cars=0, noise=0.0)
    clip = SyntheticClip(cfg)
    camera = camera_of(clip)
    stab = Stabilizer(EngineConfig(camera=camera))
    for i in range(len(clip)):
        res = stab.process(clip.frame(i))
    assert res.output is not None
    ref = cv2.GaussianBlur(clip.reference_view().astype(np.float32), (0, 0), 1.0)
    out = cv2.GaussianBlur(res.output.astype(np.float32), (0, 0), 1.0)
    inner = (slice(20, 340), slice(20, 620))
    diff = float(np.abs(out - ref)[inner].mean())
    assert diff < 2.0, diff  # grey levels: resampling only
    # without the lens the output is the distorted view: much farther from it
    plain = Stabilizer(EngineConfig())
    for i in range(len(clip)):
        res = plain.process(clip.frame(i))
    assert res.output is not None
    distorted = cv2.GaussianBlur(res.output.astype(np.float32), (0, 0), 1.0)
    assert float(np.abs(distorted - ref)[inner].mean()) > 2 * diff


def test_texture_poor_ground_falls_back_to_direct_registration() -> None:
    cfg = texture_poor_scene(60, 0.0)
    clip = SyntheticClip(cfg)
    stab = Stabilizer(EngineConfig())
    estimators = [stab.process(clip.frame(i), render=False).estimator for i in range(len(clip))]
    assert estimators.count("direct") >= 0.9 * len(clip)
    direct = _scores(cfg, (COMBI,))["combi-per"]
    # 0.62 px with the inverse-compositional ECC (1.06 with OpenCV's solver alone)
    assert direct.lock_share >= 0.95 and direct.mean_px <= 0.9, direct
    off = _scores(cfg, (COMBI,), direct={"enabled": False})["combi-per"]
    assert off.lock_share < 0.5 and off.mean_px > direct.mean_px, off


def test_texture_poor_ground_with_sensor_noise_is_registered_by_the_direct_fallback() -> None:
    """The same ground with noise of 3 grey levels: the reference's corners are its
    noise, and their tracks agree loosely near wherever they start, which kept the
    direct fallback from running (three grounds: locked 10-27 %, 5.6-9.0 px). Weak
    corners count only where they match their reference patch: none does, so ECC
    registers the frames (locked 100 %, 1.0-1.35 px with OpenCV's ECC solver alone, 0.39-0.52
    with the inverse-compositional one)."""
    cfg = texture_poor_scene(60, 3.0)
    noisy = _scores(cfg, (COMBI,))["combi-per"]
    assert noisy.lock_share >= 0.95 and noisy.mean_px <= 0.8, noisy
    off = _scores(cfg, (COMBI,), tracker={"noise_corners": 0.0})["combi-per"]
    assert off.lock_share < 0.5 and off.mean_px > 2.0 * noisy.mean_px, off


@pytest.mark.media
def test_real_parking_lot_stays_locked(media_dir: object) -> None:
    from pathlib import Path

    from service.media.video import read_frames

    path = Path(str(media_dir)) / "topdown_parkinglot_intel_768x432.mp4"
    if not path.is_file():
        pytest.skip(f"{path} not found")
    stab = Stabilizer(EngineConfig())
    corrections = []
    for frame in read_frames(path):
        res = stab.process(frame, render=False)
        corrections.append(float(np.abs(res.corners).mean()))
    c = stab.counters
    assert c.locked >= 0.95 * c.frames, c
    # the camera drifts a few px over the clip; the applied correction never jumps
    assert max(np.abs(np.diff(corrections))) < 2.0


@pytest.mark.slow
def test_stress_sweep_subset() -> None:
    """Every 5th clip of the seeded stress sweep at 640x360 (those without a rolling
    shutter, whose correction is tested with the gyro system), against the sweep targets:
    max at most 2 px on observable frames, mean at most 0.3 px over the subset, combi-per
    never more than 0.05 px worse than reglpos-per."""
    from service.evaluation.stress import sweep_source
    from service.sim.sweep import stress_sweep

    sweep = [
        c
        for c in stress_sweep(50, 0, 640, 360, 2.0)[::5]
        if "rolling_shutter" not in c.disturbances
    ]
    means = []
    for item in sweep:
        # the engines get the clip's camera model, as an operator enters it
        s = {x.method: x for x in score_clip(sweep_source(item), (COMBI, REGLPOS))}
        combi, reg = s["combi-per"], s["reglpos-per"]
        assert combi.max_px <= 2.0, (item.name, combi)
        assert combi.mean_px <= reg.mean_px + 0.05, (item.name, combi, reg)
        means.append(combi.mean_px)
    assert np.mean(means) <= 0.3, means


@pytest.mark.slow
def test_six_minutes_of_afternoon_light() -> None:
    """The afternoon preset (a 25 % illumination swing over minutes, cloud shadows,
    exposure steps), 6 minutes at 320x180 sampled at 4 fps (the light changes over minutes,
    not frames): every minute's mean within 0.3 px and no drift (measured 0.02-0.03 px;
    the issue saw 1.35 px at the swing's peak on a 720p clip)."""
    cfg = SceneConfig.afternoon(width=320, height=180, fps=4.0, n_frames=1440)
    s = _scores(cfg, (COMBI,))["combi-per"]
    per_minute = s.per_frame.reshape(-1, 240).mean(axis=1)
    assert per_minute.max() <= 0.3, per_minute
    assert abs(s.drift_px_per_min) <= 0.05, s
