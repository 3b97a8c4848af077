"""How short-term trajectory and registration combine into the applied warp.

One :class:`Combiner` per :class:`Mode`; the paper's settings are these combiners over
the same estimators and filters (registry :data:`COMBINERS`). All elements are
full-resolution warps; the notation is docs/CONVENTIONS.md's:

- ``S_i``: frame i-1 -> frame i (short-term estimate), ``T_i = S_i ∘ T_{i-1}``: ref -> i;
- ``R_i``: frame i -> ref (registration estimate);
- ``W_i``: frame i -> output (the applied warp).

Per frame the stabilizer calls ``advance(S_i)``, then (registration modes)
``registration_guesses()`` and ``update(R_i or None, strong)``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from enum import Enum
from typing import Protocol

from service.engine.config import EngineConfig, LossConfig, Mode, Space
from service.engine.filters import KalmanWarpFilter, MotionFilter
from service.engine.geometry import max_corner_distance
from service.engine.warps import Warp


@dataclass(frozen=True, slots=True)
class Step:
    """Outcome of one frame. warp: frame i -> output; accepted: the registration was fused."""

    warp: Warp
    accepted: bool


class Combiner(Protocol):
    """A mode's state machine (trajectory, filter) producing the applied warp."""

    @property
    def uses_registration(self) -> bool: ...

    @property
    def uses_trajectory(self) -> bool:
        """Whether ``advance`` needs the short-term estimate (Raw: no)."""
        ...

    def reset(self, identity: Warp) -> None:
        """A new reference frame: every state back to the identity."""
        ...

    def advance(self, short: Warp | None) -> None:
        """A new frame with short-term motion ``S_i`` (None: unknown, identity assumed)."""
        ...

    def registration_guesses(self) -> list[Warp]:
        """Guesses of ``R_i`` (frame i -> ref) to initialise the registration, best first:
        the prediction, then the last accepted registration (empty: no prior)."""
        ...

    def update(self, reg: Warp | None, strong: bool = False) -> Step:
        """Fuse ``R_i`` (None: failed) and return the applied warp. ``strong``: the
        registration has overwhelming support (see :class:`Gate`)."""
        ...

    def resync(self, applied: Warp) -> None:
        """Make the state reproduce ``applied`` as this frame's warp (after a rejection)."""
        ...


class Verdict(Enum):
    """What to do with a registration (see :class:`Gate`)."""

    ACCEPT = "accept"  # fuse it into the filter
    REBASE = "rebase"  # trust it, restart the trajectory / filter on it
    REJECT = "reject"  # coast


class Gate:
    """Decides whether a registration is fused, trusted over the trajectory, or rejected.

    Distances are max frame-corner distances in full-res px, threshold ``gate_px``:

    - ACCEPT: the measurement is close to the filter's prediction (a strong registration
      farther than ``rebase_px`` from it: REBASE, the trajectory jumped).
    - REBASE: it is not, but the registration itself is close to the last accepted
      registration: the trajectory jumped (e.g. the short-term estimate followed a
      passing car), not the registration. Or the registration is *strong* (at least
      ``strong_inliers`` inliers and ``strong_ratio`` of its tracked points): its own
      support outweighs the trajectory, whatever state the trajectory and the filter are
      in (a fast gust, a lost short-term step, a long coast). Also after more than
      ``snap_after`` consecutive rejected measurements that agree with each other (the
      measurement: ``R_i ∘ T_i`` for the combiners with a trajectory, which stays put while
      the camera moves, so a streak builds during a gust too).
    - REJECT: otherwise.
    """

    def __init__(self, cfg: LossConfig, w: int, h: int, identity: Warp) -> None:
        self._cfg = cfg
        self._w, self._h = w, h
        self._streak = 0
        self._last_rejected: Warp | None = None
        # The reference frame is registered to itself by definition.
        self._last_accepted: Warp = identity

    def _close(self, a: Warp, b: Warp, px: float | None = None) -> bool:
        d = max_corner_distance(a.to_matrix(), b.to_matrix(), self._w, self._h)
        return d <= (self._cfg.gate_px if px is None else px)

    @property
    def last_accepted(self) -> Warp:
        """The last registration that was fused or trusted (frame -> reference)."""
        return self._last_accepted

    def check(self, prior: Warp, z: Warp, reg: Warp, strong: bool = False) -> Verdict:
        """Verdict on measurement ``z`` (the filter's measurement, built from the raw
        registration ``reg``: frame i -> reference) against the filter's ``prior``;
        ``strong``: the registration's own support is overwhelming."""
        verdict = Verdict.REJECT
        if self._close(prior, z):
            jumped = strong and not self._close(prior, z, self._cfg.rebase_px)
            verdict = Verdict.REBASE if jumped else Verdict.ACCEPT
        elif strong or self._close(reg, self._last_accepted):
            verdict = Verdict.REBASE
        else:
            # Agreement is judged on the measurement z, not on the raw registration: with a
            # trajectory, z = R_i ∘ T_i holds still while the camera moves (a gust after a
            # blank: every R_i differs from the last by the frame's motion, z does not).
            last = self._last_rejected
            self._streak = self._streak + 1 if last is not None and self._close(last, z) else 1
            self._last_rejected = z
            if self._streak > self._cfg.snap_after:
                verdict = Verdict.REBASE
        if verdict is not Verdict.REJECT:
            self._streak = 0
            self._last_rejected = None
            self._last_accepted = reg
        return verdict


class RawCombiner:
    """Raw: the input, untouched (W = Id)."""

    uses_registration = False
    uses_trajectory = False

    def __init__(self, identity: Warp, size: tuple[int, int], cfg: EngineConfig) -> None:
        self._id = identity

    def reset(self, identity: Warp) -> None:
        self._id = identity

    def advance(self, short: Warp | None) -> None:
        return None

    def registration_guesses(self) -> list[Warp]:
        return []

    def update(self, reg: Warp | None, strong: bool = False) -> Step:
        return Step(self._id, False)

    def resync(self, applied: Warp) -> None:
        return None


class StabKalCombiner:
    """StabKal, Eq. (3): ``W = F(T_i) ∘ T_i^-1`` with F the Kalman-smoothed trajectory."""

    uses_registration = False
    uses_trajectory = True

    def __init__(self, identity: Warp, size: tuple[int, int], cfg: EngineConfig) -> None:
        self._cfg = cfg
        self._filter: MotionFilter = KalmanWarpFilter(identity, cfg.filter)
        self.reset(identity)

    def reset(self, identity: Warp) -> None:
        self._t = identity
        self._filter = KalmanWarpFilter(identity, self._cfg.filter)

    def advance(self, short: Warp | None) -> None:
        if short is not None:
            self._t = short.compose(self._t)
        self._filter.predict()

    def registration_guesses(self) -> list[Warp]:
        return []

    def update(self, reg: Warp | None, strong: bool = False) -> Step:
        smooth = self._filter.update(self._t)
        return Step(smooth.compose(self._t.inverse()), False)

    def resync(self, applied: Warp) -> None:
        self._filter.shift(applied.compose(self._t))


class RegLPosCombiner:
    """RegLPos, Eq. (1): ``W = R_i``, registration initialised at ``R_{i-1}``.

    Failed frames coast on the short-term motion: ``W_i = W_{i-1} ∘ S_i^-1``.
    """

    uses_registration = True
    uses_trajectory = True

    def __init__(self, identity: Warp, size: tuple[int, int], cfg: EngineConfig) -> None:
        self.reset(identity)

    def reset(self, identity: Warp) -> None:
        self._last = identity
        self._coast = identity

    def advance(self, short: Warp | None) -> None:
        self._coast = self._last if short is None else self._last.compose(short.inverse())

    def registration_guesses(self) -> list[Warp]:
        return [self._last]

    def update(self, reg: Warp | None, strong: bool = False) -> Step:
        self._last = reg if reg is not None else self._coast
        return Step(self._last, reg is not None)

    def resync(self, applied: Warp) -> None:
        self._last = applied


class RegKalCombiner:
    """RegKal: ``W = F(R_i)``, the Kalman-filtered registration, initialised from the
    Kalman prediction. Failed frames coast: the estimate follows ``S_i^-1``."""

    uses_registration = True
    uses_trajectory = True

    def __init__(self, identity: Warp, size: tuple[int, int], cfg: EngineConfig) -> None:
        self._cfg = cfg
        self._size = size
        self._gate = Gate(cfg.loss, *self._size, identity)
        self._filter: MotionFilter = KalmanWarpFilter(identity, cfg.filter)
        self._prior = identity
        self._short: Warp | None = None

    def reset(self, identity: Warp) -> None:
        self._filter = KalmanWarpFilter(identity, self._cfg.filter)
        self._gate = Gate(self._cfg.loss, *self._size, identity)
        self._prior = identity

    def advance(self, short: Warp | None) -> None:
        self._short = short
        self._prior = self._filter.predict()

    def registration_guesses(self) -> list[Warp]:
        return [self._prior, self._gate.last_accepted]

    def update(self, reg: Warp | None, strong: bool = False) -> Step:
        if reg is not None:
            verdict = self._gate.check(self._prior, reg, reg, strong)
            if verdict is Verdict.ACCEPT:
                return Step(self._filter.update(reg), True)
            if verdict is Verdict.REBASE:
                self._filter.reset(reg)
                return Step(reg, True)
        coast = self._prior if self._short is None else self._prior.compose(self._short.inverse())
        self._filter.shift(coast)
        return Step(coast, False)

    def resync(self, applied: Warp) -> None:
        self._filter.shift(applied)


class CombiCombiner:
    """Combi, Eq. (11)-(13), with the homography feedback term of Section 4.2.

    ``D_i = R_i ∘ T_i`` (ref -> ref) carries the slow trajectory drift and the fast
    registration jitter; the Kalman filter keeps the slow part, ``F(D_i)``, and
    ``W_i = F(D_i) ∘ T_i^-1``. Without a registration, ``F`` is the prediction and the
    output coasts on the trajectory. Feedback (perspective; ``delta`` = FilterConfig.decay):
    ``G = interp(Id, F^-1, delta)``, ``T_i <- T_i ∘ G`` and ``F <- F ∘ G``; the output
    ``F ∘ T^-1`` is unchanged by it, and the trajectory's drift decays geometrically.
    """

    uses_registration = True
    uses_trajectory = True

    def __init__(self, identity: Warp, size: tuple[int, int], cfg: EngineConfig) -> None:
        self._cfg = cfg
        self._size = size
        self._delta = cfg.filter.decay if cfg.method.space is Space.PERSPECTIVE else 0.0
        self.reset(identity)

    def reset(self, identity: Warp) -> None:
        self._id = identity
        self._t = identity
        self._t_inv = identity
        self._filter: MotionFilter = KalmanWarpFilter(identity, self._cfg.filter)
        self._gate = Gate(self._cfg.loss, *self._size, identity)
        self._prior = identity
        self._broken = False

    def advance(self, short: Warp | None) -> None:
        if short is not None:
            self._t = short.compose(self._t)
            self._t_inv = self._t.inverse()
        self._broken = short is None  # this frame's trajectory step is unknown
        self._prior = self._filter.predict()

    def registration_guesses(self) -> list[Warp]:
        return [self._prior.compose(self._t_inv), self._gate.last_accepted]

    def update(self, reg: Warp | None, strong: bool = False) -> Step:
        accepted = False
        f = self._prior
        if reg is not None:
            d = reg.compose(self._t)
            verdict = self._gate.check(self._prior, d, reg, strong)
            if verdict is Verdict.ACCEPT and self._broken:
                verdict = Verdict.REBASE  # no short-term step: D is not a drift measurement
            accepted = verdict is not Verdict.REJECT
            if verdict is Verdict.ACCEPT:
                f = self._filter.update(d)
            elif verdict is Verdict.REBASE:
                # Trust the registration over the trajectory: T = R^-1 ∘ F makes D = F
                # (no innovation) and the output W = F ∘ T^-1 = R on this frame.
                self._t = reg.inverse().compose(f)
                self._t_inv = self._t.inverse()
        applied = f.compose(self._t_inv)
        if self._delta > 0.0:
            g = self._id.interpolate(f.inverse(), self._delta)
            self._t = self._t.compose(g)
            self._t_inv = self._t.inverse()
            self._filter.shift(f.compose(g))
        return Step(applied, accepted)

    def resync(self, applied: Warp) -> None:
        self._filter.shift(applied.compose(self._t))


# Mode -> factory(identity element of the space, frame (w, h), config) -> combiner.
COMBINERS: dict[Mode, Callable[[Warp, tuple[int, int], EngineConfig], Combiner]] = {
    Mode.RAW: RawCombiner,
    Mode.STAB_KAL: StabKalCombiner,
    Mode.REG_LPOS: RegLPosCombiner,
    Mode.REG_KAL: RegKalCombiner,
    Mode.COMBI: CombiCombiner,
}


def make_combiner(identity: Warp, size: tuple[int, int], cfg: EngineConfig) -> Combiner:
    """The combiner of ``cfg.method``'s mode for (w, h) frames, starting at ``identity``."""
    return COMBINERS[cfg.method.mode](identity, size, cfg)


__all__ = ["COMBINERS", "Combiner", "Gate", "Step", "Verdict", "make_combiner"]
