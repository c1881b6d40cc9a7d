"""Fixtures shared by the test modules (module-scoped: each module gets its own, as when they were local)."""
import pytest

from o3dskin.synth import Generator
from o3dskin.template import load_template


@pytest.fixture(scope="module")
def tpl():
    """The embedded MakeHuman template (game_engine rig)."""
    return load_template()


@pytest.fixture(scope="module")
def gen():
    """The ground-truth generator, seed 0 (test_synth uses its own seed)."""
    return Generator(0)
