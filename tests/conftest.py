import json
from pathlib import Path

import numpy as np
import pytest
from hypothesis import settings

# Property tests check properties, not speed: no per-example wall-clock deadline (hypothesis's
# default 200 ms failed test_se2_round_trip at 277 ms on a loaded 2-core machine), and derandomized
# so that a run is reproducible. Tests' own @settings override only the fields they name.
settings.register_profile("r2se", deadline=None, derandomize=True)
settings.load_profile("r2se")

FIXTURES = Path(__file__).parent / "fixtures"
PARITY_FILES = sorted((FIXTURES / "navsim_parity").glob("parity_*.json"))


def load_parity(path):
    from r2se.data.io import scene_from_dict

    d = json.loads(Path(path).read_text())
    return scene_from_dict(d["scene"], str(path)), d["cases"]


@pytest.fixture(scope="session")
def parity():
    return [load_parity(p) for p in PARITY_FILES]


@pytest.fixture
def rng():
    return np.random.default_rng(0)


@pytest.fixture(scope="session")
def smoke_data(tmp_path_factory):
    """The smoke preset of the embedded benchmark (seed 0), built once per test session, with its held-out sample
    beside it (``smoke-heldout``, which a run on this benchmark picks its specialist on). Read-only."""
    from r2se.bench.build import build

    out = tmp_path_factory.mktemp("smoke_session") / "smoke"
    build("smoke", out, seed=0, workers=2, progress=False)
    build("smoke-heldout", out.with_name("smoke-heldout"), seed=0, workers=2, progress=False)
    return out
