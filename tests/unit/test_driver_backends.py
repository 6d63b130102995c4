"""Backend specifics: the registry, the fake arm's physics and determinism, barrett's clear refusal."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from services.arm_model import DEFAULT_WAM_MJCF, load_arm_model
from services.wam_driver.backends import (
    BackendUnavailableError,
    backend_names,
    create_backend,
    register_backend,
)
from services.wam_driver.backends import barrett as barrett_module
from services.wam_driver.backends.barrett import BarrettBackend
from services.wam_driver.backends.fake import Q_REST_RIGHT, FakeBackend
from services.wam_driver.config import DriverConfig

ARM = load_arm_model()


def test_registry():
    assert {"fake", "barrett"} <= set(backend_names())
    assert isinstance(create_backend(DriverConfig(), arm=ARM), FakeBackend)
    with pytest.raises(TypeError):
        create_backend(DriverConfig(), arm=ARM, no_such_option=1)  # unknown options are refused
    with pytest.raises(ValueError, match="module:Class"):
        register_backend("x", "no_colon")


def test_fake_acceleration_is_mujocos_forward_dynamics():
    m = mujoco.MjModel.from_xml_path(str(DEFAULT_WAM_MJCF))
    d = mujoco.MjData(m)
    rng = np.random.default_rng(3)
    for _ in range(20):
        q, qd = rng.uniform(ARM.q_min + 0.1, ARM.q_max - 0.1), rng.uniform(-2, 2, 7)
        tau = rng.uniform(-ARM.tau_max, ARM.tau_max)
        fake = FakeBackend(DriverConfig(), q0=q, qd0=qd, arm=ARM, substeps=1)
        fake.open()
        fake.activate()
        fake.write(tau)
        fake.advance(1_000)  # 1 us: the velocity change / h is the acceleration
        qdd_fake = (fake.read().qd - qd) / 1e-6
        d.qpos[:], d.qvel[:], d.ctrl[:] = q, qd, tau
        mujoco.mj_forward(m, d)
        np.testing.assert_allclose(qdd_fake, d.qacc, rtol=1e-6, atol=1e-6)


def _run_fake(seed: int) -> np.ndarray:
    fake = FakeBackend(DriverConfig(), arm=ARM)
    fake.open()
    fake.activate()
    rng = np.random.default_rng(seed)
    for _ in range(200):
        fake.write(rng.uniform(-ARM.tau_max, ARM.tau_max) * 0.2)
        fake.advance()
    return fake.read().q


def test_fake_is_deterministic():
    np.testing.assert_array_equal(_run_fake(1), _run_fake(1))
    assert not np.array_equal(_run_fake(1), _run_fake(2))


def test_fake_time_belongs_to_the_caller_and_it_is_braked_when_inactive():
    fake = FakeBackend(DriverConfig(), arm=ARM, stamp0_ns=5)
    fake.open()
    fake.advance()
    s = fake.read()
    assert s.stamp_ns == 5 + 2_000_000
    np.testing.assert_array_equal(s.q, Q_REST_RIGHT)  # not active: braked
    fake.activate()
    fake.write(np.zeros(7))
    fake.advance()
    assert not np.array_equal(fake.read().q, Q_REST_RIGHT)  # active with no torque: it falls
    assert fake.read().stamp_ns == 5 + 4_000_000
    with pytest.raises(ValueError, match="back in time"):
        fake.advance(-1)


def test_barrett_fails_at_open_naming_what_is_missing(monkeypatch):
    backend = create_backend(DriverConfig(backend="barrett", backend_options={"can_interface": "can7"}))
    assert isinstance(backend, BarrettBackend)
    monkeypatch.setattr(barrett_module.ctypes.util, "find_library", lambda name: None)
    monkeypatch.setattr(barrett_module.importlib.util, "find_spec", lambda name: None)
    with pytest.raises(BackendUnavailableError) as info:
        backend.open()
    message = str(info.value)
    assert "libbarrett" in message and "python-can" in message
    assert "'can7'" in message and "/sys/class/net/can7" in message
    assert "500 Hz" in message
    assert backend.state == "closed"


def test_barrett_needs_500_hz():
    with pytest.raises(ValueError, match="500 Hz"):
        BarrettBackend(DriverConfig(control_period_ns=1_000_000))
