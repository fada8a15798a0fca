"""Fixtures shared by the unit and the integration tests: paper scenarios, the run summary's
keys and bit equality of float arrays."""

from __future__ import annotations

import functools
import os

import numpy as np
import pytest

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
PAPER = os.path.join(REPO, "config", "paper")

# the keys every run summary carries (simulate, launch and inspect --json): a contract
SUMMARY_KEYS = frozenset({
    "N", "protocol", "t_final", "dt", "steps", "d", "delta", "max_zeta_tail", "coherent_after",
    "max_czeta_tilde_tail", "rho_final", "alpha_final", "wall_s", "steps_per_s",
})


def _bits(a) -> np.ndarray:
    return np.ascontiguousarray(np.asarray(a, dtype=np.float64)).view(np.uint64)


def _bit_equal(a, b) -> bool:
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return a.shape == b.shape and np.array_equal(_bits(a), _bits(b))


@functools.cache
def _load_paper(stem: str):
    from deltasync_ros.design import synthesize
    from deltasync_ros.scenario import load_scenario

    scenario = load_scenario(os.path.join(PAPER, f"{stem}.yaml"))
    return scenario, synthesize(scenario.model, scenario.protocol)


@pytest.fixture
def paper():
    """Path of a paper scenario by stem, e.g. paper("collab_vicsek_n5")."""
    return lambda stem: os.path.join(PAPER, f"{stem}.yaml")


@pytest.fixture(scope="session")
def load_paper():
    """(scenario, design) of a paper scenario by stem, loaded and synthesized once."""
    return _load_paper


@pytest.fixture(scope="session")
def summary_keys():
    """The keys every run summary carries."""
    return SUMMARY_KEYS


@pytest.fixture(scope="session")
def bit_equal():
    """bit_equal(a, b): same shape and the same float64 bits (NaN payloads included)."""
    return _bit_equal
