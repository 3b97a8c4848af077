"""A registration engine's state as plain JSON-able values, and back (no I/O here).

:meth:`Stabilizer.export_state` walks the engine's object graph (estimators, tracker,
combiner, Kalman filter, reference images at processing resolution, lock, counters) and
turns it into a tree of dicts, lists, strings and numbers; :meth:`Stabilizer.
restore_state` rebuilds the same graph, so a restored engine continues exactly where the
original stopped (same reference, same trajectory and filter state, same lock).

This is deliberately *not* pickle: only classes of the engine's own modules (and filterpy's
Kalman filter, numpy functions it holds) can be named in a state, pydantic models are
re-validated, arrays carry dtype and shape. A state received from another process can
therefore not run arbitrary code; anything else raises :class:`StateError`.

Encoding of a node:

- ``None``, ``bool``, ``int``, ``float`` (``{"$f": "nan"|"inf"|"-inf"}`` when not finite),
  ``str``: themselves; ``list``: a list; ``tuple`` / ``set`` / ``dict``: ``{"$t": [...]}``,
  ``{"$s": [...]}``, ``{"$d": [[key, value], ...]}``;
- a numpy array: ``{"$a": base64, "dtype": str, "shape": [...]}`` (an object array of
  ``None`` only, filterpy's measurement after a coasting update: ``{"$nones": shape}``); a
  numpy scalar: ``{"$n": value, "dtype": str}``;
- an enum member: ``{"$e": "module:Class", "v": value}``; a pydantic model:
  ``{"$m": "module:Class", "v": model_dump(mode="json")}``;
- a scipy ``Rotation``: ``{"$rot": quaternions (x, y, z, w) array, "single": bool}``; a
  numpy ``Generator`` (PCG64): ``{"$rng": its bit generator's state}``;
- a function: ``{"$fn": "module:name"}``; a bound method: ``{"$bm": node, "name": str}``;
- any other object (of an allowed module): ``{"$o": "module:Class", "id": n, "v":
  {attr: node}}`` the first time, ``{"$r": n}`` where the same object appears again
  (shared objects stay shared). The attributes its class names in ``__derived__`` (caches
  it rebuilds from the others when they are None) are exported as None.
"""

from __future__ import annotations

import base64
import dataclasses
import enum
import importlib
import math
import types
from collections.abc import Mapping
from typing import Any

import numpy as np
from pydantic import BaseModel
from scipy.spatial.transform import Rotation

STATE_VERSION = 4
"""2: Counters.searches_skipped; 3: the registration's weak reference corners; 4: the direct
registration's templates (derived), whether the last frame was registered directly. A
state of an earlier version lacks them: the engine starts afresh."""

_ALLOWED_PREFIXES = ("service.engine.", "service.camera_model", "service.gyro.")
_ALLOWED_EXACT = {
    "filterpy.kalman.kalman_filter:KalmanFilter",
    "filterpy.kalman.EKF:ExtendedKalmanFilter",
    "filterpy.kalman.UKF:UnscentedKalmanFilter",
    "filterpy.kalman.sigma_points:MerweScaledSigmaPoints",
}
_ALLOWED_FUNCTION_MODULES = (
    "numpy",
    "numpy.linalg",
    "scipy.linalg.",
    "service.engine.",
    "service.gyro.",
)


class StateError(ValueError):
    """A state that cannot be exported (an unsupported object) or restored (malformed,
    another version, a class outside the allowed modules)."""


def _name(obj: type | types.FunctionType | Any) -> str:
    return f"{obj.__module__}:{obj.__qualname__}"


def _allowed_class(path: str) -> bool:
    module = path.split(":", 1)[0]
    return path in _ALLOWED_EXACT or any(
        module == p.rstrip(".") or module.startswith(p) for p in _ALLOWED_PREFIXES
    )


def _allowed_function(path: str) -> bool:
    module = path.split(":", 1)[0]
    return any(module == p.rstrip(".") or module.startswith(p) for p in _ALLOWED_FUNCTION_MODULES)


def _resolve(path: str) -> Any:
    module, _, qualname = path.partition(":")
    try:
        obj: Any = importlib.import_module(module)
        for part in qualname.split("."):
            obj = getattr(obj, part)
    except (ImportError, AttributeError) as exc:
        raise StateError(f"unknown name {path!r} in state") from exc
    return obj


def _attrs(obj: object) -> dict[str, Any]:
    """An object's attributes: its ``__dict__`` and its slots (all classes of the MRO)."""
    out: dict[str, Any] = dict(getattr(obj, "__dict__", {}))
    for cls in type(obj).__mro__:
        slots = cls.__dict__.get("__slots__", ())
        for slot in (slots,) if isinstance(slots, str) else slots:
            if slot in ("__dict__", "__weakref__") or slot in out:
                continue
            if hasattr(obj, slot):
                out[slot] = getattr(obj, slot)
    return out


def _default_missing_fields(obj: object) -> None:
    """A dataclass restored from a state exported before some of its fields existed (a
    counter added since): those fields take their defaults, as a new instance's would.
    A field without a default stays missing, and the state's reader fails on it."""
    if not dataclasses.is_dataclass(obj):
        return
    for f in dataclasses.fields(obj):
        if hasattr(obj, f.name):
            continue
        if f.default is not dataclasses.MISSING:
            object.__setattr__(obj, f.name, f.default)
        elif f.default_factory is not dataclasses.MISSING:
            object.__setattr__(obj, f.name, f.default_factory())


class _Encoder:
    def __init__(self, skip: frozenset[str], substitute: Mapping[int, object]) -> None:
        self._ids: dict[int, int] = {}
        self._keep: list[object] = []  # ids are only unique while the objects live
        self._skip = skip
        self._substitute = substitute

    def node(self, v: Any) -> Any:
        v = self._substitute.get(id(v), v)
        if isinstance(v, enum.Enum):  # first: a StrEnum member is a str too
            return {"$e": _name(type(v)), "v": v.value}
        if v is None or isinstance(v, bool | str):
            return v
        if isinstance(v, int) and not isinstance(v, np.generic):
            return v
        if isinstance(v, float) and not isinstance(v, np.generic):
            return v if math.isfinite(v) else {"$f": repr(v)}
        if isinstance(v, np.ndarray):
            if v.dtype == object:
                if all(x is None for x in v.flat):  # filterpy's z after update(None)
                    return {"$nones": list(v.shape)}
                raise StateError("object arrays cannot be exported")
            arr = np.ascontiguousarray(v)
            return {
                "$a": base64.b64encode(arr.tobytes()).decode("ascii"),
                "dtype": arr.dtype.str,
                "shape": list(arr.shape),
            }
        if isinstance(v, np.generic):
            return {"$n": self.node(v.item()), "dtype": v.dtype.str}
        if isinstance(v, list):
            return [self.node(x) for x in v]
        if isinstance(v, tuple):
            return {"$t": [self.node(x) for x in v]}
        if isinstance(v, set | frozenset):
            return {"$s": [self.node(x) for x in sorted(v, key=repr)]}
        if isinstance(v, dict):
            return {"$d": [[self.node(k), self.node(x)] for k, x in v.items()]}
        if isinstance(v, Rotation):
            return {"$rot": self.node(np.asarray(v.as_quat())), "single": bool(v.single)}
        if isinstance(v, np.random.Generator):
            if not isinstance(v.bit_generator, np.random.PCG64):
                raise StateError(f"cannot export a {type(v.bit_generator).__name__} generator")
            return {"$rng": self.node(v.bit_generator.state)}
        if isinstance(v, BaseModel):
            path = _name(type(v))
            if not _allowed_class(path):
                raise StateError(f"cannot export a {path}")
            return {"$m": path, "v": v.model_dump(mode="json")}
        if isinstance(v, types.MethodType):
            return {"$bm": self.node(v.__self__), "name": v.__func__.__name__}
        if callable(v) and hasattr(v, "__qualname__") and not isinstance(v, type):
            path = _name(v)
            if not _allowed_function(path) or _resolve(path) is not v:
                raise StateError(f"cannot export the function {path}")
            return {"$fn": path}
        return self.obj(v)

    def obj(self, v: object) -> Any:
        ref = self._ids.get(id(v))
        if ref is not None:
            return {"$r": ref}
        path = _name(type(v))
        if not _allowed_class(path) or isinstance(v, type):
            raise StateError(f"cannot export a {path}")
        n = self._ids[id(v)] = len(self._ids)
        self._keep.append(v)
        derived: frozenset[str] = getattr(type(v), "__derived__", frozenset())
        attrs = {
            k: None if k in derived else self.node(x)
            for k, x in _attrs(v).items()
            if k not in self._skip
        }
        return {"$o": path, "id": n, "v": attrs}


class _Decoder:
    def __init__(self) -> None:
        self._objs: dict[int, object] = {}

    def node(self, v: Any) -> Any:
        if v is None or isinstance(v, bool | int | float | str):
            return v
        if isinstance(v, list):
            return [self.node(x) for x in v]
        if not isinstance(v, dict):
            raise StateError(f"unexpected {type(v).__name__} in state")
        try:
            return self._tagged(v)
        except StateError:
            raise
        except (KeyError, TypeError, ValueError) as exc:
            raise StateError(f"malformed state node: {exc}") from exc

    def _tagged(self, v: dict[str, Any]) -> Any:
        if "$f" in v:
            return float(v["$f"])
        if "$a" in v:
            arr = np.frombuffer(base64.b64decode(v["$a"]), dtype=np.dtype(v["dtype"]))
            return arr.reshape(tuple(int(s) for s in v["shape"])).copy()
        if "$nones" in v:
            shape = tuple(int(d) for d in v["$nones"])
            if len(shape) > 4 or math.prod(shape) > 4096:
                raise StateError(f"an array of None of shape {shape}")
            return np.full(shape, None, dtype=object)
        if "$n" in v:
            return np.dtype(v["dtype"]).type(self.node(v["$n"]))
        if "$t" in v:
            return tuple(self.node(x) for x in v["$t"])
        if "$s" in v:
            return {self.node(x) for x in v["$s"]}
        if "$d" in v:
            return {self.node(k): self.node(x) for k, x in v["$d"]}
        if "$e" in v:
            return self._class(v["$e"])(v["v"])
        if "$rot" in v:
            quat = np.asarray(self.node(v["$rot"]), dtype=np.float64)
            single = v["single"] is True
            ok = quat.shape == (4,) if single else (quat.ndim == 2 and quat.shape[1] == 4)
            if not ok:
                raise StateError(f"a rotation of shape {quat.shape}")
            if not np.isfinite(quat).all():
                raise StateError("a rotation with a non-finite quaternion")
            return Rotation.from_quat(quat)  # ValueError (a zero quaternion): malformed
        if "$rng" in v:
            state = self.node(v["$rng"])
            if not isinstance(state, dict) or state.get("bit_generator") != "PCG64":
                raise StateError("only PCG64 generators can be restored")
            gen = np.random.PCG64()
            try:
                gen.state = state  # type: ignore[assignment]  # a PCG64 state dict
            except (ArithmeticError, KeyError, TypeError, ValueError) as exc:
                raise StateError(f"a malformed generator state: {exc!r}") from exc
            return np.random.Generator(gen)
        if "$m" in v:
            cls = self._class(v["$m"])
            if not (isinstance(cls, type) and issubclass(cls, BaseModel)):
                raise StateError(f"{v['$m']} is not a model")
            return cls.model_validate(v["v"])
        if "$fn" in v:
            if not _allowed_function(v["$fn"]):
                raise StateError(f"function {v['$fn']!r} not allowed in a state")
            fn = _resolve(v["$fn"])
            if not callable(fn) or isinstance(fn, type):
                raise StateError(f"{v['$fn']} is not a function")
            return fn
        if "$bm" in v:
            owner = self.node(v["$bm"])
            return getattr(owner, str(v["name"]))
        if "$r" in v:
            return self._objs[int(v["$r"])]
        if "$o" in v:
            cls = self._class(v["$o"])
            obj: object = object.__new__(cls)
            self._objs[int(v["id"])] = obj
            for key, x in v["v"].items():
                object.__setattr__(obj, str(key), self.node(x))
            _default_missing_fields(obj)
            return obj
        raise StateError(f"unknown state node with keys {sorted(v)}")

    def _class(self, path: str) -> type:
        if not _allowed_class(path):
            raise StateError(f"class {path!r} not allowed in a state")
        cls = _resolve(path)
        if not isinstance(cls, type):
            raise StateError(f"{path} is not a class")
        return cls


def encode_attrs(
    attrs: dict[str, Any],
    skip: frozenset[str] = frozenset(),
    substitute: Mapping[int, object] | None = None,
) -> dict[str, Any]:
    """``attrs`` (an object's attributes) as a JSON-able state; StateError when some value
    cannot be exported. ``skip``: attribute names left out at every level. ``substitute``:
    ``id(obj) -> replacement``, exported wherever ``obj`` appears (the caller keeps ``obj``
    alive; every reference to it stays one shared object in the state)."""
    enc = _Encoder(skip, substitute or {})
    return {"version": STATE_VERSION, "attrs": {k: enc.node(v) for k, v in attrs.items()}}


def decode_attrs(state: dict[str, Any]) -> dict[str, Any]:
    """The attributes of :func:`encode_attrs`; StateError when malformed."""
    if not isinstance(state, dict) or state.get("version") != STATE_VERSION:
        raise StateError(f"not an engine state of version {STATE_VERSION}")
    attrs = state.get("attrs")
    if not isinstance(attrs, dict):
        raise StateError("engine state without attributes")
    dec = _Decoder()
    return {str(k): dec.node(v) for k, v in attrs.items()}
