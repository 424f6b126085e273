"""Shared fixtures: the paper rig, its parameter vector, the paper's specimen models, and the
paper's test (its 30 Hz reference and initial state)."""

from __future__ import annotations

import numpy as np
import pytest

from backstep.paper import paper_initial_state, paper_reference
from backstep.reference import SineReference
from backstep.rig import Rig, paper_rig
from backstep.specimen import SpecimenModel, paper_case

PAPER_GAINS = np.array([900.0, 1000.0, 1000.0, 1000.0])


@pytest.fixture(scope="session")
def rig() -> Rig:
    return paper_rig()


@pytest.fixture(scope="session")
def p(rig: Rig) -> np.ndarray:
    return rig.parameter_vector()


@pytest.fixture(scope="session")
def case1(rig: Rig) -> SpecimenModel:
    return paper_case(1, rig)


@pytest.fixture(scope="session")
def cases(rig: Rig) -> dict[int, SpecimenModel]:
    return {k: paper_case(k, rig) for k in (1, 2, 3)}


@pytest.fixture(scope="session")
def ref(rig: Rig) -> SineReference:
    """The paper's test: a 30 Hz sine 0.8-1.8 V (position reference in metres)."""
    return paper_reference(rig)


@pytest.fixture(scope="session")
def x0(rig: Rig) -> tuple[float, float, float, float]:
    """The paper's initial state."""
    return paper_initial_state(rig)


#: Doctests that tune, identify or design an experiment (seconds each): marked slow, so the
#: default run (the fast loop) leaves them to the full suite (``pytest -m ""``). Doctests
#: take no decorators; they are named here by the object whose docstring holds them.
SLOW_DOCTESTS = frozenset({
    "tuning.tuner",
    "backstep.identification.identify",
    "backstep.excitation",
    "backstep.baseline",
})


@pytest.fixture
def gcc_builds(monkeypatch: pytest.MonkeyPatch) -> list[str]:
    """The names of the libraries gcc builds while the test runs (backstep.compile's
    ``shared_library`` calls that reach gcc or the cache), in order."""
    import backstep.compile

    built: list[str] = []
    real = backstep.compile.shared_library

    def counting(source, name, flags, key=None):  # type: ignore[no-untyped-def]
        built.append(name)
        return real(source, name, flags, key)

    monkeypatch.setattr(backstep.compile, "shared_library", counting)
    return built


@pytest.hookimpl(tryfirst=True)
def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    for item in items:
        if isinstance(item, pytest.DoctestItem) and item.name in SLOW_DOCTESTS:
            item.add_marker(pytest.mark.slow)
