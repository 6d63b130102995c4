"""Fixtures the unit tests share: the arm model (Pinocchio, from the same MJCF as MuJoCo) and its IK."""

import pytest

from services.arm_model import load_arm_model
from services.planner.ik import IKSolver


@pytest.fixture(scope="module")
def arm():
    return load_arm_model()


@pytest.fixture(scope="module")
def ik(arm):
    return IKSolver(arm)
