"""Typed configuration of the offline stabilizer, with the paper's values as defaults.

One frozen pydantic model per stage, composed into :class:`EmdConfig`. Units: "proc px" are
pixels of the downscaled grey image the features are detected on, "px" full-resolution
pixels, frames are frame counts. Conventions: docs/CONVENTIONS.md, "Offline stabilizer".
"""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict, Field


class _Frozen(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class MotionConfig(_Frozen):
    """SIFT features, ratio-test matching and MSAC fits (Section IV.A)."""

    proc_width: int = Field(
        320,
        ge=96,
        le=1920,
        description="width of the grey image SIFT runs on, proc px (never upsampled); SIFT "
        "doubles it internally for its first octave",
    )
    max_features: int = Field(
        500, ge=16, le=5000, description="SIFT keypoints kept per frame (paper: 500-800)"
    )
    ratio: float = Field(
        0.8,
        gt=0.0,
        lt=1.0,
        description="Lowe ratio test: a match is kept when its distance is below ratio x the "
        "second-best distance",
    )
    msac_threshold: float = Field(
        1.5, gt=0.0, le=20.0, description="MSAC inlier threshold of the homography, proc px"
    )
    msac_confidence: float = Field(0.995, gt=0.5, lt=1.0, description="MSAC confidence")
    msac_max_iters: int = Field(2000, ge=10, le=100000, description="MSAC iterations at most")
    min_inliers: int = Field(
        12, ge=4, le=1000, description="fewer MSAC inliers: the pair's motion is unknown (Id)"
    )
    cell_threshold: float = Field(
        1.5,
        gt=0.0,
        le=50.0,
        description="matches within this distance of the homography (proc px) feed the "
        "per-cell residual motion (parallax, rolling shutter), which is also bounded by it; "
        "beyond it they are outliers (4 px let the occluding bird of the real cockatoo clip "
        "bend the mesh: Liu stability 0.44 vs 0.67, distortion 0.86 vs 0.93)",
    )
    cell_prior: float = Field(
        3.0,
        ge=0.0,
        le=1000.0,
        description="pseudo-count of the homography's own local motion in every cell's "
        "residual: cells with few matches follow the global homography",
    )


class MeshConfig(_Frozen):
    """Spatial structure consistency over the mesh (Section IV.B, Eq. 1-2)."""

    rows: int = Field(8, ge=1, le=32, description="mesh cells vertically (paper: 8)")
    cols: int = Field(8, ge=1, le=32, description="mesh cells horizontally (paper: 8)")
    consistency: float = Field(
        4.0,
        ge=0.0,
        le=100.0,
        description="lambda of Eq. 1: weight of the saliency-weighted neighbour consistency "
        "against the data term (the paper gives no value; 4 averages the cells' estimation "
        "noise over their neighbours: real phone clip Liu stability 0.50 at 1, 0.58 at 4)",
    )
    jacobi_iters: int = Field(30, ge=0, le=1000, description="Jacobi iterations of Eq. 2")
    max_modes: int = Field(
        8,
        ge=1,
        le=2048,
        description="the cells' offset paths are smoothed through at most this many "
        "principal temporal modes (SVD over the cells), not one EMD per cell",
    )
    mode_energy: float = Field(
        0.995,
        gt=0.0,
        le=1.0,
        description="fewer modes when these already carry this share of the offsets' energy",
    )
    saliency_size: int = Field(
        64, ge=16, le=512, description="side of the square image spectral-residual saliency uses"
    )


class SignalConfig(_Frozen):
    """EMD and the IMF-ratio optimisation (Section V.A, Eq. 3-4)."""

    fidelity: float = Field(
        0.1, ge=0.0, le=100.0, description="W of Eq. 4: weight of ||X - S||_1 (paper: 0.1)"
    )
    max_imfs: int = Field(
        -1, ge=-1, le=64, description="IMFs EMD extracts at most before the residue; -1 = all"
    )
    max_sifting: int = Field(
        200, ge=5, le=10000, description="sifting iterations per IMF at most (PyEMD)"
    )
    lp_segment: int = Field(
        2000,
        ge=100,
        le=10**7,
        description="longer signals get their IMF ratios per segment of this many frames "
        "(the simplex time grows faster than linearly: 1.2 s at 5000 frames, 25 s at 15000 "
        "on the shared 2-core machine); EMD itself always runs on the whole signal",
    )
    lp_overlap: int = Field(
        200,
        ge=10,
        le=10**6,
        description="frames over which the ratios of neighbouring segments are cross-faded",
    )


class SmoothingConfig(_Frozen):
    """Feature-centric re-weighting (Section V.B, Eq. 5)."""

    enabled: bool = Field(True, description="apply Eq. 5 after the IMF-ratio optimisation")
    window: int = Field(60, ge=2, le=10000, description="omega_t: neighbouring frames (paper: 60)")
    sigma: float = Field(
        10.0,
        gt=0.0,
        le=1e4,
        description="standard deviation of G_t, px (paper: 10); angle and scale are compared "
        "as the displacement they cause at the frame's half diagonal",
    )
    weight: float = Field(
        0.4, ge=0.0, le=1.0, description="W~ of Eq. 5: share of the second term (paper: 0.4)"
    )
    literal: bool = Field(
        False,
        description="the first Gaussian of Eq. 5 compares the original signal S as printed; "
        "false (default): it compares the optimised T^ like the second one (the printed form "
        "copies the jitter back into the path, see service/emd/smoothing.py)",
    )


class CompletionConfig(_Frozen):
    """Filling the lost border from neighbouring frames (Section V.C, Eq. 6-10)."""

    enabled: bool = Field(False, description="fill the regions the stabilized view lost")
    match_ratio: float = Field(
        0.65,
        ge=0.0,
        le=1.0,
        description="a neighbour joins the adaptive temporal range while its SIFT match "
        "ratio with the frame is at least this (paper: 65 %); definition in CONVENTIONS.md",
    )
    min_matches: int = Field(
        20, ge=4, le=5000, description="a neighbour with fewer MSAC inliers never qualifies"
    )
    max_range: int = Field(
        8, ge=1, le=200, description="E at most: neighbours considered on each side, frames"
    )
    range_features: int = Field(
        200,
        ge=16,
        le=5000,
        description="the strongest SIFT keypoints of two frames matched for neighbours "
        "beyond the previous frame (match ratio and homography; the cost of the range)",
    )
    seam_px: int = Field(6, ge=0, le=64, description="width of the blended band at every seam, px")
    extrapolate: bool = Field(
        True, description="fill what no neighbour covers by smooth extrapolation (push-pull)"
    )


class RenderConfig(_Frozen):
    """Warping the frames through the mesh (one cv2.remap per image)."""

    neutral_zoom: bool = Field(
        True,
        description="scale every output of the clip by one constant about the centre so "
        "that the warps' scales have a geometric mean of 1: the output shows the input at "
        "its own scale on average, with no systematic zoom-in from the smoothed scale and "
        "the mesh (which Liu's cropping ratio counts as cropping; real phone clip: 1.0007 "
        "mean scale before); stability is unchanged (a constant conjugation)",
    )
    map_step: int = Field(
        8,
        ge=1,
        le=64,
        description="the sampling map is evaluated exactly every map_step px and upsampled "
        "bilinearly in between",
    )


class EmdConfig(_Frozen):
    """Everything the offline stabilizer needs; JSON round-trips for a later job runner."""

    threads: int = Field(
        2,
        ge=1,
        le=16,
        description="threads of both passes: pass 1 detects SIFT features of the next "
        "frames while the current one is matched, pass 2 renders the next frames while the "
        "current one is handed out; the results are identical whatever the count",
    )

    motion: MotionConfig = Field(default_factory=MotionConfig)
    mesh: MeshConfig = Field(default_factory=MeshConfig)
    signal: SignalConfig = Field(default_factory=SignalConfig)
    smoothing: SmoothingConfig = Field(default_factory=SmoothingConfig)
    completion: CompletionConfig = Field(default_factory=CompletionConfig)
    render: RenderConfig = Field(default_factory=RenderConfig)
