"""What a command imports before it needs it. ``service.engine`` names its parts lazily,
so a feed definition's config needs neither OpenCV's engine nor filterpy nor scipy (1.3 s
and 40 MB), and ``stillpoint demo`` imports its API and feed stack only after it has
started its local workers, whose own imports then overlap its (as ``serve`` does)."""

from __future__ import annotations

import subprocess
import sys

import pytest

HEAVY = (
    "fastapi",
    "filterpy",
    "scipy",
    "service.feeds",
    "service.api",
    "service.engine.stabilizer",
)


def _imported(module: str) -> set[str]:
    code = f"import sys, {module}; print(' '.join(sorted(sys.modules)))"
    out = subprocess.run(
        [sys.executable, "-c", code], check=True, capture_output=True, text=True
    ).stdout
    return set(out.split())


@pytest.mark.parametrize(
    "module", ["service.engine.config", "service.runtime.demo", "service.runtime.serve"]
)
def test_a_light_module_imports_no_engine_and_no_api(module: str) -> None:
    assert not set(HEAVY) & _imported(module)


def test_the_engine_package_still_names_its_parts() -> None:
    import service.engine as engine
    from service.engine.stabilizer import Stabilizer

    assert engine.Stabilizer is Stabilizer
    assert set(engine.__all__) <= set(dir(engine))
    for name in engine.__all__:
        assert getattr(engine, name).__name__ == name
    with pytest.raises(AttributeError, match="no attribute 'Nope'"):
        _ = engine.Nope  # type: ignore[attr-defined]
