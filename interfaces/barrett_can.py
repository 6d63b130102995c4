"""The Barrett WAM's CAN protocol as this stack speaks it: identifiers, properties, packets, transmission.

It is a contract between processes like the messages of `interfaces/`: the `barrett` backend
(services/wam_driver/backends/barrett.py) speaks it as the host, the simulated pucks of sim_bridge
(sim_bridge/pucks.py) answer it as the arm, and both take every number from here. Pure: no bus I/O.

Every constant is a fact of Barrett's open-source libbarrett (github.com/BarrettTechnology/libbarrett) or of
its predecessor libbt, cited by file and line; the code is written from those facts, not copied. Files:

- puck.h          include/barrett/products/puck.h (commit 1d1fdba)
- puck-inl.h      include/barrett/products/detail/puck-inl.h (commit 1d1fdba)
- puck.cpp        src/products/puck.cpp (commit 1d1fdba)
- puck_group.h    include/barrett/products/puck_group.h (commit 71fc840)
- motor_puck.h    include/barrett/products/motor_puck.h (commit 0e78fa9)
- motor_puck.cpp  src/products/motor_puck.cpp (commit 0e78fa9)
- property_list   include/barrett/products/detail/property_list.h (the enum) and src/products/property_list.cpp
                  (commit 2fec8f2: the id tables per puck type and firmware version)
- safety_module   include/barrett/products/safety_module.h (commit 01cebbc), src/products/safety_module.cpp
                  (commit 0decabe)
- low_level_wam   include/barrett/products/detail/low_level_wam-inl.h (commit 1d1fdba)
- product_manager include/barrett/products/product_manager.h (commit 1d6a5d2)
- wam7w.conf      config/wam7w.conf (commit 71aa5cc)
- libbt bus.c     Barrett's older C library (libbt, src/bus.c), whose motor-mode values libbarrett keeps

A CAN frame here is (arbitration_id, data): an 11-bit standard identifier and 0..8 data bytes.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# ---- identifiers (puck.h) ---------------------------------------------------------------------------------
HOST_ID = 0  #: node id of the control PC (puck.h:107)
MIN_PUCK_ID, MAX_PUCK_ID = 1, 31  #: node ids of pucks (puck.h:105-106)
NODE_ID_WIDTH = 5  #: bits of a node id (puck.h:108)
NODE_ID_MASK = 0x1F  #: (puck.h:109)
GROUP_MASK = 0x400  #: set in a destination that is a group, not one node (puck.h:125)
FROM_MASK = 0x3E0  #: sender bits of an identifier (puck.h:126)
TO_MASK = 0x41F  #: destination bits (node id or group) of an identifier (puck.h:127)
SET_MASK = 0x80  #: first data byte: set (not get) a property (puck.h:129)
PROPERTY_MASK = 0x7F  #: first data byte: the property id (puck.h:130)
ROLE_MASK = 0x1F  #: ROLE's low bits give the puck's kind (puck.h:132)
WAKE_UP_TIME_S = 1.0  #: a woken puck needs this long before it answers (puck.h:134, 1000000 us)

# Groups (puck_group.h:52-71): broadcast destinations and the groups replies are sent to.
BGRP_WAM = GROUP_MASK | 4  #: the whole WAM, pucks 1-7 (puck_group.h:55)
BGRP_LOWER_WAM = GROUP_MASK | 1  #: packed-torque group of pucks 1-4 (puck_group.h:56)
BGRP_UPPER_WAM = GROUP_MASK | 2  #: packed-torque group of pucks 5-7 (puck_group.h:57)
FGRP_OTHER = GROUP_MASK | 6  #: where a puck sends the reply to an ordinary get (puck_group.h:64)
FGRP_MOTOR_POSITION = GROUP_MASK | 3  #: where a puck sends its motor position (puck_group.h:67)

SAFETY_MODULE_ID = 10  #: node id of the safety module (product_manager.h:89)
FIRST_WAM_ID = 1  #: the WAM's pucks are ids 1..7 (product_manager.h:90)
WAM_PUCK_IDS = tuple(range(FIRST_WAM_ID, FIRST_WAM_ID + 7))
#: Packed-torque groups in the order libbarrett fills them: 4 pucks per group (motor_puck.h:44,
#: low_level_wam-inl.h:66-86 builds the groups from BGRP_LOWER_WAM and BGRP_UPPER_WAM).
TORQUE_GROUPS = ((BGRP_LOWER_WAM, (1, 2, 3, 4)), (BGRP_UPPER_WAM, (5, 6, 7)))
PUCKS_PER_TORQUE_GROUP = 4  #: (motor_puck.h:44)

# ---- property values ----------------------------------------------------------------------------------------
STATUS_RESET, STATUS_ERR, STATUS_READY = 0, 1, 2  #: STAT: RESET is the monitor (asleep), READY awake (puck.h:148-150)
ROLE_TATER, ROLE_GIMBALS, ROLE_SAFETY = 0, 1, 2  #: ROLE & ROLE_MASK (puck.h:151-154); TATER is a WAM motor puck
ROLE_ABSOLUTE_ENCODER = 256  #: ROLE bit: the puck has an absolute encoder (low_level_wam-inl.h:162-163)
#: Motor puck MODE (libbt bus.c:53-61, "Control_mode states"): idle (motors off), torque (current) control.
MODE_IDLE, MODE_TORQUE = 0, 2
#: Safety module MODE (safety_module.h:46-48): E-stop, idle (Shift-idle), active (Shift-activate).
SAFETY_ESTOP, SAFETY_IDLE, SAFETY_ACTIVE = 0, 1, 2
#: How the pendant names the modes (safety_module.cpp:176)
SAFETY_MODE_NAMES = {SAFETY_ESTOP: "E-stop", SAFETY_IDLE: "Shift-idle", SAFETY_ACTIVE: "Shift-activate"}
DEFAULT_IPNM = 2700  #: puck current units per N m of motor torque, the default (later puck.h, DEFAULT_IPNM)
MAX_PUCK_TORQUE = 8191  #: a torque command saturates at +-this (14-bit signed; motor_puck.h:45)
VELOCITY_LIMIT_SCALE = 0x1000  #: safety VL1/VL2 hold [m/s] x this (safety_module.cpp:128-129)
VELOCITY_FAULT_HISTORY = 5  #: IFAULT value that ignores the next velocity fault (safety_module.h:99)
#: PEN (the pendant's state, safety_module.cpp:132-173): 5 parameters of 3 one-hot bits each (bit 0 safe,
#: 1 warning, 2 fault) from bit 0 up, in this order (safety_module.h:82-85).
PEN_PARAMETERS = ("velocity", "torque", "voltage", "heartbeat", "other")
PEN_SAFE, PEN_WARNING, PEN_FAULT = 1, 2, 4


# ---- property ids ---------------------------------------------------------------------------------------------
# A property's id depends on the puck's kind and firmware version (property_list.cpp's tables, indexed by the
# enum of property_list.h). The ids of the properties used here, read from those tables:
#   monitor (asleep, any version): PL_Monitor[0] (property_list.cpp:8)
#   motor pucks with VERS >= 175:  PL_Motor[20] (property_list.cpp:44, chosen at its getPropertyIdNoThrow)
#   safety module with VERS >= 61: PL_Safety[8] (property_list.cpp:20, chosen the same way)
PROPERTY_IDS: dict[str, dict[str, int]] = {
    #            VERS ROLE STAT MODE   P   T  CTS IPNM MECH ZERO PEN VL1 VL2 TL1 TL2 IFAULT
    "monitor": dict(VERS=0, ROLE=1, STAT=5),
    "motor": dict(VERS=0, ROLE=1, STAT=5, MODE=8, P=48, T=42, CTS=68, IPNM=86, MECH=66),
    "safety": dict(VERS=0, ROLE=1, STAT=5, MODE=8, ZERO=42, PEN=43, VL1=45, VL2=46, TL1=47, TL2=48, IFAULT=55),
}
MIN_MOTOR_VERS = 175  #: firmware of the motor-puck table above (property_list.cpp, PT_Motor: fwVers >= 175)
MIN_SAFETY_VERS = 61  #: firmware of the safety table above (property_list.cpp, PT_Safety: fwVers >= 61)


def property_id(kind: str, name: str) -> int:
    """The id of property `name` on a puck of `kind` ('monitor', 'motor', 'safety')."""
    try:
        return PROPERTY_IDS[kind][name]
    except KeyError:
        raise ValueError(f"barrett CAN: no property {name!r} on a {kind} puck in this stack's table") from None


def check_firmware(kind: str, vers: int, puck_id: int) -> str | None:
    """Why a puck's firmware is not one whose property ids this module knows (None if it is)."""
    need = {"motor": MIN_MOTOR_VERS, "safety": MIN_SAFETY_VERS}[kind]
    if vers < need:
        return (f"puck {puck_id} ({kind}) has firmware VERS {vers}; this backend knows the property ids of "
                f"VERS >= {need} only (property_list.cpp): add that version's table to interfaces/barrett_can.py")
    return None


# ---- identifiers --------------------------------------------------------------------------------------------
def encode_id(from_id: int, to_id: int) -> int:
    """The 11-bit identifier of a frame from node `from_id` to node or group `to_id` (puck.h:117-119)."""
    return (to_id & TO_MASK) | ((from_id & NODE_ID_MASK) << NODE_ID_WIDTH)


def decode_id(can_id: int) -> tuple[int, int]:
    """(from node, to node or group) of an identifier (puck.h:120-123)."""
    return (can_id & FROM_MASK) >> NODE_ID_WIDTH, can_id & TO_MASK


def host_to(to_id: int) -> int:
    """The identifier of a frame from the host to a node or group (puck.h:111-113)."""
    return encode_id(HOST_ID, to_id)


# ---- property get / set (puck-inl.h) -------------------------------------------------------------------------
def get_request(prop_id: int) -> bytes:
    """The data of a get: one byte, the property id without SET_MASK (puck-inl.h:168-176)."""
    return bytes([prop_id & PROPERTY_MASK])


def set_request(prop_id: int, value: int) -> bytes:
    """The data of a set: id | SET_MASK, 0, then the value as 4 little-endian bytes (puck-inl.h:149-166)."""
    return bytes([(prop_id & PROPERTY_MASK) | SET_MASK, 0]) + (int(value) & 0xFFFFFFFF).to_bytes(4, "little")


def property_reply(prop_id: int, value: int) -> bytes:
    """A puck's answer to a get: the same layout as a set (puck.cpp:84-122 parses it; 6 bytes here)."""
    return set_request(prop_id, value)


def parse_set(data: bytes) -> tuple[int, int] | None:
    """(property id, value) of a set or of a property reply; None if `data` is not one.

    Length 4 or 6, SET_MASK in the first byte, 0 in the second; the value little-endian from byte 2,
    sign-extended from the last byte (puck.cpp:88-121).
    """
    if len(data) not in (4, 6) or not data[0] & SET_MASK or data[1] != 0:
        return None
    return data[0] & PROPERTY_MASK, int.from_bytes(data[2:], "little", signed=True)


def parse_get(data: bytes) -> int | None:
    """The property id of a get request; None if `data` is not one."""
    if len(data) != 1 or data[0] & SET_MASK:
        return None
    return data[0] & PROPERTY_MASK


# ---- motor positions (motor_puck.cpp:70-102) --------------------------------------------------------------------
POSITION_BITS = 22  #: a position reply carries a 22-bit two's-complement count (motor_puck.cpp:92-98)
POSITION_MIN, POSITION_MAX = -(1 << (POSITION_BITS - 1)), (1 << (POSITION_BITS - 1)) - 1


def position_reply(counts: int) -> bytes:
    """A motor puck's position answer: 3 bytes, big-endian, 22 bits (motor_puck.cpp:92-95)."""
    if not POSITION_MIN <= counts <= POSITION_MAX:
        raise ValueError(f"barrett CAN: motor position {counts} counts is outside the 22-bit reply")
    raw = counts & ((1 << POSITION_BITS) - 1)
    return bytes([(raw >> 16) & 0x3F, (raw >> 8) & 0xFF, raw & 0xFF])


def parse_position(data: bytes) -> int | None:
    """The motor position [counts] of a position reply (3 or 6 bytes, motor_puck.cpp:72); None otherwise."""
    if len(data) not in (3, 6):
        return None
    raw = ((data[0] & 0x3F) << 16) | (data[1] << 8) | data[2]
    return raw - (1 << POSITION_BITS) if raw & (1 << (POSITION_BITS - 1)) else raw


# ---- packed torques (motor_puck.cpp:33-67) ------------------------------------------------------------------------
def pack_torques(torque_prop_id: int, currents: list[int] | tuple[int, ...]) -> bytes:
    """One torque packet for up to 4 pucks of a group: 14-bit signed values, most significant bits first.

    Layout (motor_puck.cpp:39-41): byte 0 is T | SET_MASK, then the values A, B, C, D packed back to
    back, 14 bits each; 8 bytes for 4 values, else 1 + 2 n (an unused tail reads 0 here).
    """
    n = len(currents)
    if not 1 <= n <= PUCKS_PER_TORQUE_GROUP:
        raise ValueError(f"barrett CAN: a torque packet holds 1..4 values, got {n}")
    bits = 0
    for i in range(PUCKS_PER_TORQUE_GROUP):
        value = int(currents[i]) if i < n else 0
        if not -MAX_PUCK_TORQUE <= value <= MAX_PUCK_TORQUE:
            raise ValueError(f"barrett CAN: torque command {value} is outside +-{MAX_PUCK_TORQUE}")
        bits = (bits << 14) | (value & 0x3FFF)
    body = bits.to_bytes(7, "big")
    length = 8 if n == PUCKS_PER_TORQUE_GROUP else 1 + 2 * n
    return (bytes([(torque_prop_id & PROPERTY_MASK) | SET_MASK]) + body)[:length]


def unpack_torques(data: bytes) -> tuple[int, list[int]] | None:
    """(property id, the 4 values) of a torque packet; None if it is not one (3, 5, 7 or 8 bytes)."""
    if len(data) not in (3, 5, 7, 8) or not data[0] & SET_MASK:
        return None
    body = bytes(data[1:]) + bytes(8 - len(data))
    bits = int.from_bytes(body, "big")
    values = []
    for i in range(PUCKS_PER_TORQUE_GROUP):
        raw = (bits >> (14 * (3 - i))) & 0x3FFF
        values.append(raw - 0x4000 if raw & 0x2000 else raw)
    return data[0] & PROPERTY_MASK, values


# ---- the pendant state (safety_module.cpp:132-173) ----------------------------------------------------------------
def pen_value(params: dict[str, int], mode: int) -> int:
    """A PEN word: each parameter's one-hot bits, the lights of `mode` and "no button pressed"."""
    word = 0
    for i, name in enumerate(PEN_PARAMETERS):
        word |= params.get(name, PEN_SAFE) << (3 * i)
    word |= (1 << 25) if mode == SAFETY_ACTIVE else 0  # activate light (safety_module.cpp:154)
    word |= (1 << 24) if mode == SAFETY_IDLE else 0  # idle light (safety_module.cpp:155)
    word |= (1 << 27) | (1 << 26)  # bits 27 and 26 set: no button pressed (safety_module.cpp:140-142)
    return word


def pen_faults(pen: int) -> list[str]:
    """The safety parameters a PEN word reports in FAULT (e.g. ['velocity'])."""
    return [name for i, name in enumerate(PEN_PARAMETERS) if (pen >> (3 * i)) & 0x7 == PEN_FAULT]


# ---- the transmission (wam7w.conf, low_level_wam-inl.h) --------------------------------------------------------------
#: Joint to motor angles of the 7-DoF WAM with wrist (wam7w.conf:7-13, low_level.j2mp): motor = J2MP @ joint.
#: Joints 2-3 and 5-6 are coupled differentials.
WAM7_J2MP = np.array([
    [-42.0, 0, 0, 0, 0, 0, 0],
    [0, 28.25, -16.8155, 0, 0, 0, 0],
    [0, -28.25, -16.8155, 0, 0, 0, 0],
    [0, 0, 0, -18.0, 0, 0, 0],
    [0, 0, 0, 0, 9.7, -9.7, 0],
    [0, 0, 0, 0, 9.7, 9.7, 0],
    [0, 0, 0, 0, 0, 0, -14.93],
])
WAM7_HOME = (0.0, -1.9, 0.0, 3.14, 0.0, 0.0, 0.0)  #: joint angles at zeroing [rad] (wam7w.conf:6)
#: libbarrett's joint-velocity low-pass cutoff [rad/s] (wam7w.conf, joint_velocity_filter.omega_p)
WAM7_VELOCITY_CUTOFF_RAD_S = 180.0


@dataclass(frozen=True)
class Transmission:
    """Joint <-> motor <-> puck units of one arm, as libbarrett's LowLevelWam computes them.

    motor angle = j2mp joint angle; joint torque = j2mp^T motor torque (power is conserved: the torque map
    is m2jp^T, low_level_wam-inl.h:56-57). Puck positions are motor angles x CTS / 2 pi (motor_puck.cpp:25-27),
    puck torques motor torques x IPNM (low_level_wam-inl.h:123-127), floored (motor_puck.h:37).
    """

    j2mp: np.ndarray  #: (7, 7) joint to motor angles
    cts: tuple[int, ...]  #: encoder counts per motor revolution, per puck
    ipnm: tuple[int, ...]  #: current units per N m of motor torque, per puck

    def __post_init__(self) -> None:
        j2mp = np.array(self.j2mp, dtype=float)
        if j2mp.shape != (7, 7) or abs(np.linalg.det(j2mp)) < 1e-9:
            raise ValueError("barrett transmission: j2mp must be an invertible 7 x 7 matrix")
        if len(self.cts) != 7 or len(self.ipnm) != 7 or min(self.cts) <= 0 or min(self.ipnm) <= 0:
            raise ValueError(f"barrett transmission: need 7 positive CTS and IPNM, got {self.cts}, {self.ipnm}")
        object.__setattr__(self, "j2mp", j2mp)

    @property
    def m2jp(self) -> np.ndarray:
        return np.linalg.inv(self.j2mp)

    def counts_to_q(self, counts: np.ndarray) -> np.ndarray:
        """Joint angles [rad] of the pucks' motor positions [counts] (low_level_wam-inl.h:117-121, 202)."""
        motor_rad = np.asarray(counts, dtype=float) * (2 * np.pi / np.asarray(self.cts, dtype=float))
        return self.m2jp @ motor_rad

    def q_to_counts(self, q: np.ndarray) -> np.ndarray:
        """Motor positions [counts] of joint angles q [rad], floored as a puck's encoder reads them."""
        motor_rad = self.j2mp @ np.asarray(q, dtype=float)
        return np.floor(motor_rad * (np.asarray(self.cts, dtype=float) / (2 * np.pi))).astype(np.int64)

    def tau_to_currents(self, tau: np.ndarray) -> np.ndarray:
        """Puck torque commands of joint torques tau [N m]: IPNM m2jp^T tau, saturated, floored."""
        motor_nm = self.m2jp.T @ np.asarray(tau, dtype=float)
        raw = motor_nm * np.asarray(self.ipnm, dtype=float)
        return np.floor(np.clip(raw, -MAX_PUCK_TORQUE, MAX_PUCK_TORQUE)).astype(np.int64)

    def currents_to_tau(self, currents: np.ndarray) -> np.ndarray:
        """Joint torques [N m] that puck torque commands produce: j2mp^T (currents / IPNM)."""
        motor_nm = np.asarray(currents, dtype=float) / np.asarray(self.ipnm, dtype=float)
        return self.j2mp.T @ motor_nm


def wam7_transmission(cts: int = 4096, ipnm: int = DEFAULT_IPNM) -> Transmission:
    """The WAM7's transmission with the same CTS and IPNM on every puck (4096 counts per revolution: the
    WAM's motor encoders, as libbt hard-codes them when it defines a position, bt wambot 4096 / 2 pi)."""
    return Transmission(WAM7_J2MP, (cts,) * 7, (ipnm,) * 7)
