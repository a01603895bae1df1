import os
import warnings

import numpy as np
import pytest

os.environ.setdefault("OMP_NUM_THREADS", "1")

from physmbrl import paper  # noqa: E402
from physmbrl.physics.system import URDF_DIR, System, example_robot_data_dir  # noqa: E402


@pytest.fixture(scope="session")
def erd_double_pendulum() -> str:
    return str(example_robot_data_dir() / "double_pendulum_description" / "urdf" / "double_pendulum.urdf")


@pytest.fixture(scope="session")
def erd_double_pendulum_continuous() -> str:
    return str(example_robot_data_dir() / "double_pendulum_description" / "urdf" / "double_pendulum_continuous.urdf")


def load(name: str) -> System:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return System(URDF_DIR / f"{name}.urdf" if name in paper.SYSTEMS else name)


@pytest.fixture
def rng():
    return np.random.default_rng(12345)
