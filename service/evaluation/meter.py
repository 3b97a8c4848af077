"""Every measure of one method on one clip, fed one output frame at a time.

All methods go through the same path: the rendered output frame (black borders) is reduced
to the 576-px processing resolution with its valid mask (pixels fully inside the non-black
area), then fed to the fd/mpvd/fgr meter of ``service.quality``, to ITF and to the
inter-frame motion fit of Liu et al.'s stability. Registration error (synthetic
clips) uses ``service.quality.registration_error`` on the exact applied warps when
they are known (Stillpoint, raw) and on the warps implied by the ECC residual otherwise;
for known warps the ECC estimate is computed too and its disagreement reported.

The EMD paper's measures (``service.emd.metrics``) sit beside Liu et al.'s, measured the
same way for every method: the **Cropping Rate** (share of the input frame's SIFT features
that survive in the output, every ``paper_stride`` frames) and the **Stability Rate**
(low-frequency share of the Hilbert energy of the output's camera path, the chained
inverse of the same inter-frame motions Liu's stability uses).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from service.arrays import Matrix
from service.emd.metrics import OutputMeter, path_components, stability_rate
from service.engine.geometry import Scaling
from service.engine.image import proc_size, to_gray
from service.evaluation.clips import Source
from service.evaluation.ecc import EccResidualEstimator
from service.evaluation.geometry import estimate_motion, grid_distance, valid_mask
from service.evaluation.itf import ItfAccumulator
from service.evaluation.liu import cropping_ratio, distortion, stability_components
from service.quality import QualityMeter, WarpedFrame, registration_error

PROC_WIDTH = 576


@dataclass
class Timing:
    """Seconds the method itself took (not the measurement), and its frames.

    seconds: wall clock. cpu_seconds: CPU time, all threads (robust to a busy machine).
    codec_*: FFmpeg peers only, the decode + encode share, timed without the filter.
    """

    seconds: float = 0.0
    cpu_seconds: float = 0.0
    frames: int = 0
    codec_seconds: float = 0.0
    codec_cpu_seconds: float = 0.0

    @staticmethod
    def _rate(frames: int, seconds: float) -> float:
        return frames / seconds if seconds > 0 else math.nan

    @property
    def fps(self) -> float:
        return self._rate(self.frames, self.seconds)

    @property
    def cpu_fps(self) -> float:
        """Frames per CPU-second."""
        return self._rate(self.frames, self.cpu_seconds)

    @property
    def filter_fps(self) -> float:
        return self._rate(self.frames, self.seconds - self.codec_seconds)

    @property
    def filter_cpu_fps(self) -> float:
        return self._rate(self.frames, self.cpu_seconds - self.codec_cpu_seconds)


@dataclass
class MethodMeter:
    """Accumulates one method's measures.

    source: the clip. known_warps: the method reports its applied warps (input -> output
    px), so registration error and cropping/distortion use them exactly. ecc: the residual
    estimator (synthetic clips), run every ``ecc_stride`` frames.
    """

    source: Source
    known_warps: bool
    ecc: EccResidualEstimator | None = None
    ecc_stride: int = 1
    paper_stride: int = 1
    timing: Timing = field(default_factory=Timing)

    def __post_init__(self) -> None:
        self._size = (self.source.width, self.source.height)
        self._proc = proc_size(*self._size, PROC_WIDTH)
        self._scaling = Scaling(self._size, self._proc)
        self.quality = QualityMeter(self._size, PROC_WIDTH)
        self.itf = ItfAccumulator()
        self._prev: WarpedFrame | None = None
        self._interframe: list[Matrix] = []
        self._in_out: list[Matrix] = []
        self._motion_failures = 0
        self._valid_share: list[float] = []
        self._warps: list[Matrix] = []  # exact applied warps (known) for every frame
        self._truths: list[Matrix] = []
        self._ecc_idx: list[int] = []
        self._ecc_warps: list[Matrix] = []  # warps implied by the ECC residual
        self._ecc_truths: list[Matrix] = []
        self._ecc_cc: list[float] = []
        self._ecc_failed = 0
        self._ecc_prev: Matrix | None = None
        self._disagree: list[float] = []
        self._paper = OutputMeter()
        self._chain: list[Matrix] = [np.eye(3)]  # output t px -> output 0 px
        self.frames = 0

    def _view(self, frame: NDArray[np.uint8]) -> WarpedFrame:
        gray = to_gray(frame)
        small = cv2.resize(gray, self._proc, interpolation=cv2.INTER_AREA)
        full_valid = valid_mask(gray, erode_px=1).astype(np.uint8) * 255
        valid = cv2.resize(full_valid, self._proc, interpolation=cv2.INTER_AREA) >= 255
        return WarpedFrame(np.asarray(small, dtype=np.uint8), np.asarray(valid))

    def add(
        self,
        i: int,
        input_frame: NDArray[np.uint8],
        output_frame: NDArray[np.uint8],
        warp: Matrix | None = None,
    ) -> None:
        """Add frame i: its input, the method's output (same size) and, when known, the
        applied warp (3, 3) input px -> output px."""
        view = self._view(output_frame)
        self.quality.update_warped(view)
        self.itf.add(view.gray, view.valid)
        self._valid_share.append(float(view.valid.mean()))
        if self._prev is not None:
            m = estimate_motion(self._prev.gray, view.gray, self._prev.valid)
            if m is None:
                self._motion_failures += 1
                self._chain.append(self._chain[-1])
            else:
                full = self._scaling.to_full(m)
                self._interframe.append(full)
                self._chain.append(self._chain[-1] @ np.linalg.inv(full))
        self._prev = view
        if i % self.paper_stride == 0:
            self._paper.add(input_frame, output_frame)
        if self.known_warps and warp is not None:
            self._in_out.append(np.asarray(warp, dtype=np.float64))
        else:
            small_in = cv2.resize(to_gray(input_frame), self._proc, interpolation=cv2.INTER_AREA)
            m = estimate_motion(np.asarray(small_in, np.uint8), view.gray)
            if m is not None:
                self._in_out.append(self._scaling.to_full(m))
        truth = self.source.ground_truth(i)
        if truth is not None:
            self._add_registration(i, output_frame, warp, truth)
        self.frames += 1

    def _add_registration(
        self, i: int, output_frame: NDArray[np.uint8], warp: Matrix | None, truth: Matrix
    ) -> None:
        if self.known_warps and warp is not None:
            self._warps.append(np.asarray(warp, dtype=np.float64))
            self._truths.append(truth)
        if self.ecc is None or i % self.ecc_stride != 0:
            return
        est = self.ecc.estimate(output_frame, init=self._ecc_prev)
        self._ecc_prev = est.residual
        if not est.ok:
            self._ecc_failed += 1
        self._ecc_idx.append(i)
        self._ecc_cc.append(est.cc)
        # residual R = H_i W^-1 (output -> reference)  =>  implied warp W = R^-1 H_i
        self._ecc_warps.append(np.linalg.inv(est.residual) @ truth)
        self._ecc_truths.append(truth)
        if self.known_warps and warp is not None:
            known = truth @ np.linalg.inv(warp)
            self._disagree.append(grid_distance(est.residual, known, *self._size))

    # ------------------------------------------------------------------ results
    def result(self) -> dict[str, Any]:
        """Every number of this method on this clip (JSON-ready; per-frame series included)."""
        q = self.quality.summary()
        st, sr = stability_components(self._interframe)
        rate = stability_rate(path_components(np.stack(self._chain), *self._size))
        out: dict[str, Any] = {
            "frames": self.frames,
            "fd": q.fd,
            "mpvd": q.mpvd,
            "fgr": q.fgr,
            "itf_db": self.itf.value,
            "stability": float(min(st, sr)),
            "stability_translation": st,
            "stability_rotation": sr,
            "cropping_ratio": cropping_ratio(self._in_out),
            "distortion": distortion(self._in_out),
            "warp_source_liu": "exact" if self.known_warps else "estimated",
            "valid_area": float(np.mean(self._valid_share)) if self._valid_share else math.nan,
            "cropping_rate": self._paper.cropping_rate,
            "cropping_rate_frames": len(self._paper.rates),
            "stability_rate": rate.value,
            "stability_rate_translation": rate.translation,
            "stability_rate_rotation": rate.rotation,
            "motion_fit_failures": self._motion_failures,
            "seconds": self.timing.seconds,
            "cpu_seconds": self.timing.cpu_seconds,
            "throughput_fps": self.timing.fps,
            "cpu_fps": self.timing.cpu_fps,
            "series": {
                "fd": self.quality.fd_values,
                "mpvd": self.quality.mpvd_values,
                "fgr": self.quality.fgr_values,
            },
        }
        if self.timing.codec_seconds > 0:
            out["codec_seconds"] = self.timing.codec_seconds
            out["codec_cpu_seconds"] = self.timing.codec_cpu_seconds
            out["filter_throughput_fps"] = self.timing.filter_fps
            out["filter_cpu_fps"] = self.timing.filter_cpu_fps
        fps = self.source.fps
        if self._warps:
            reg = registration_error(self._warps, self._truths, self._size, fps)
            out["registration"] = _reg_dict(reg, "exact")
            out["series"]["registration_px"] = reg.per_frame.tolist()
            out["series"]["registration_index"] = list(range(len(self._warps)))
        if self._ecc_warps:
            reg_e = registration_error(
                self._ecc_warps, self._ecc_truths, self._size, fps / self.ecc_stride
            )
            d = _reg_dict(reg_e, "ecc")
            d["ecc_stride"] = self.ecc_stride
            d["ecc_low_correlation_frames"] = self._ecc_failed
            d["ecc_cc_min"] = float(np.min(self._ecc_cc))
            out["registration_ecc"] = d
            if "registration" not in out:
                out["registration"] = d
                out["series"]["registration_px"] = reg_e.per_frame.tolist()
                out["series"]["registration_index"] = self._ecc_idx
        if self._disagree:
            dis = np.asarray(self._disagree)
            out["ecc_disagreement"] = {
                "mean_px": float(dis.mean()),
                "p95_px": float(np.percentile(dis, 95)),
                "max_px": float(dis.max()),
                "n": int(dis.size),
            }
            out["series"]["ecc_disagreement_px"] = dis.tolist()
        return out


def _reg_dict(reg: Any, source: str) -> dict[str, Any]:
    return {
        "source": source,
        "mean_px": reg.mean_px,
        "p95_px": reg.p95_px,
        "max_px": reg.max_px,
        "drift_px_per_min": reg.drift_px_per_min,
        "jitter_rms_px": reg.jitter_rms_px,
        "n": reg.n_frames,
    }
