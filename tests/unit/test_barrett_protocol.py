"""The WAM's CAN protocol (interfaces/barrett_can.py) against libbarrett's own facts and byte formulas."""

from __future__ import annotations

import numpy as np
import pytest

from interfaces import barrett_can as bc


def test_identifiers_as_libbarrett_computes_them():
    # the values libbarrett's python-binding tests assert (encodeBusId(10, 5) == 0x145, ...)
    assert bc.encode_id(10, 5) == 0x145
    assert bc.decode_id(0x082) == (4, 2)
    assert bc.host_to(3) == 0x003
    assert bc.decode_id(0x066)[0] == 3
    # a group destination keeps its group bit; replies go to the feedback groups
    assert bc.host_to(bc.BGRP_WAM) == 0x404
    assert bc.encode_id(7, bc.FGRP_MOTOR_POSITION) == 0x403 | (7 << 5)
    assert bc.decode_id(bc.encode_id(7, bc.FGRP_OTHER)) == (7, bc.FGRP_OTHER)


def test_property_ids_of_the_tables():
    assert bc.property_id("safety", "TL2") == 48  # as libbarrett's python-binding tests assert (safety, firmware 119)
    assert (bc.property_id("motor", "MODE"), bc.property_id("motor", "P"), bc.property_id("motor", "T")) == (8, 48, 42)
    assert bc.property_id("monitor", "STAT") == bc.property_id("motor", "STAT") == 5
    with pytest.raises(ValueError, match="no property 'P' on a safety puck"):
        bc.property_id("safety", "P")
    assert bc.check_firmware("motor", 175, 1) is None
    assert "VERS 160" in bc.check_firmware("motor", 160, 4) and "puck 4" in bc.check_firmware("motor", 160, 4)


@pytest.mark.parametrize("value", [0, 1, -1, 2, 255, 256, -65536, 8191, 2**31 - 1, -(2**31)])
def test_set_and_reply_round_trip(value):
    data = bc.set_request(42, value)
    assert len(data) == 6 and data[0] == 42 | 0x80 and data[1] == 0
    assert data[2:] == (value & 0xFFFFFFFF).to_bytes(4, "little")  # puck-inl.h: value byte by byte, LSB first
    assert bc.parse_set(data) == (42, value)
    assert bc.parse_get(data) is None


def test_malformed_frames_are_not_values():
    assert bc.parse_set(bytes([42])) is None  # a get
    assert bc.parse_set(bytes([42 | 0x80, 1, 0, 0])) is None  # second byte must be 0
    assert bc.parse_set(bytes([42 | 0x80, 0, 0])) is None  # length 3
    assert bc.parse_set(bytes([42, 0, 1, 0])) is None  # no SET bit
    assert bc.parse_get(bytes([5])) == 5 and bc.parse_get(bytes([5, 0])) is None
    assert bc.parse_position(bytes(4)) is None
    assert bc.unpack_torques(bytes([42])) is None and bc.unpack_torques(bytes([42, 0, 0])) is None


@pytest.mark.parametrize("counts", [0, 1, -1, 4095, -4096, bc.POSITION_MAX, bc.POSITION_MIN, 123456, -987654])
def test_position_replies_round_trip(counts):
    data = bc.position_reply(counts)
    assert len(data) == 3 and data[0] & 0xC0 == 0
    assert bc.parse_position(data) == counts
    assert bc.parse_position(data + bytes(3)) == counts  # the 6-byte form carries the same first three


def test_position_out_of_the_22_bits_refused():
    with pytest.raises(ValueError, match="22-bit"):
        bc.position_reply(bc.POSITION_MAX + 1)


def _libbarrett_pack(prop: int, pt: list[int]) -> bytes:
    """motor_puck.cpp's byte formulas (sendPackedTorques), written out independently of pack_torques."""
    n = len(pt)
    a, b, c, d = (pt + [0, 0, 0, 0])[:4]
    data = [0] * 8
    data[0] = prop | 0x80
    data[1] = (a >> 6) & 0xFF
    data[2] = ((a << 2) & 0xFC) | ((b >> 12) & 0x03)
    data[3] = (b >> 4) & 0xFF
    data[4] = ((b << 4) & 0xF0) | ((c >> 10) & 0x0F)
    data[5] = (c >> 2) & 0xFF
    data[6] = ((c << 6) & 0xC0) | ((d >> 8) & 0x3F)
    data[7] = d & 0xFF
    return bytes(data[: 8 if n == 4 else 1 + 2 * n])


@pytest.mark.parametrize("n", [1, 2, 3, 4])
def test_packed_torques_match_libbarretts_layout_and_round_trip(n):
    rng = np.random.default_rng(n)
    for _ in range(200):
        values = [int(v) for v in rng.integers(-bc.MAX_PUCK_TORQUE, bc.MAX_PUCK_TORQUE + 1, n)]
        data = bc.pack_torques(42, values)
        assert data == _libbarrett_pack(42, values)
        prop, out = bc.unpack_torques(data)
        assert prop == 42 and out[:n] == values


def test_packed_torques_refuse_what_does_not_fit():
    with pytest.raises(ValueError, match="outside"):
        bc.pack_torques(42, [8192])
    with pytest.raises(ValueError, match="1..4"):
        bc.pack_torques(42, [1, 2, 3, 4, 5])


def test_pendant_word():
    pen = bc.pen_value({"velocity": bc.PEN_FAULT}, bc.SAFETY_IDLE)
    assert bc.pen_faults(pen) == ["velocity"]
    assert pen >> 24 & 1 and not pen >> 25 & 1  # idle light on, activate light off
    assert bc.pen_faults(bc.pen_value({}, bc.SAFETY_ACTIVE)) == []
    both = bc.pen_value({"torque": bc.PEN_FAULT, "heartbeat": bc.PEN_FAULT}, bc.SAFETY_IDLE)
    assert bc.pen_faults(both) == ["torque", "heartbeat"]


def test_transmission_round_trips_within_one_count_and_one_current():
    t = bc.wam7_transmission()
    rng = np.random.default_rng(0)
    q_step = np.abs(t.m2jp) @ (2 * np.pi / np.asarray(t.cts, dtype=float))  # joint angle of one count per motor
    for _ in range(100):
        q = rng.uniform(-2.5, 2.5, 7)
        err = t.counts_to_q(t.q_to_counts(q)) - q
        assert np.all(np.abs(err) <= q_step + 1e-12)
        tau = rng.uniform(-20, 20, 7) * np.array([1, 1, 1, 1, 0.2, 0.2, 0.05])
        sent = t.currents_to_tau(t.tau_to_currents(tau))
        assert np.all(np.abs(sent - tau) <= np.abs(t.j2mp.T) @ (1.0 / np.asarray(t.ipnm)) + 1e-12)


def test_transmission_conserves_power_and_couples_the_differentials():
    t = bc.wam7_transmission()
    rng = np.random.default_rng(1)
    qd, tau = rng.normal(size=7), rng.normal(size=7)
    motor_speed, motor_torque = t.j2mp @ qd, t.m2jp.T @ tau
    assert motor_speed @ motor_torque == pytest.approx(qd @ tau)
    # wam7w.conf: joints 2 and 3 drive motors 2 and 3 together, 5 and 6 motors 5 and 6
    assert np.count_nonzero(t.j2mp[1]) == 2 and np.count_nonzero(t.j2mp[4]) == 2
    assert t.j2mp[0, 0] == -42.0 and t.j2mp[6, 6] == -14.93


def test_saturated_currents_are_clipped():
    t = bc.wam7_transmission()
    assert np.all(np.abs(t.tau_to_currents(np.full(7, 1e4))) <= bc.MAX_PUCK_TORQUE)


def test_a_bad_transmission_is_refused():
    with pytest.raises(ValueError, match="invertible"):
        bc.Transmission(np.zeros((7, 7)), (4096,) * 7, (2700,) * 7)
    with pytest.raises(ValueError, match="positive CTS"):
        bc.Transmission(bc.WAM7_J2MP, (4096,) * 6, (2700,) * 7)
