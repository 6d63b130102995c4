"""Every node declares on the bus exactly what interfaces/graph.py says, and the graph is consistent.

Each service is built as its entry point builds it (the deployment file, the node's config builder, the
node class, `Service(name, bus, session=...)`) against a recording fake of `zenoh.Session`, and driven just
far enough to declare everything: until `service.ready()` has declared its liveliness token. What it
declared (publishers, subscribers, queryables, tokens) is then compared with the graph's links for the
profile and run mode. Nothing here opens a real Zenoh session.
"""

from __future__ import annotations

import argparse
import copy
import threading
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest

from interfaces import graph, keys
from interfaces.codec import Message, encode
from interfaces.messages import ArmState, CameraCalibration
from runtime.deployment import build, bus_config, is_lockstep, load_deployment
from runtime.service import Service

REPO = Path(__file__).resolve().parents[2]
SIM_TOML = REPO / "configs" / "sim.toml"
LAB_TOML = REPO / "configs" / "lab.toml"
WAIT_S = 10.0  # wall time any one step of driving a node may take before the test gives up


# ---- a recording fake of zenoh.Session -------------------------------------------------------------------
def _matches(pattern: str, key: str) -> bool:
    """Whether concrete `key` matches key expression `pattern` ('*': exactly one non-empty chunk)."""
    p, k = pattern.split("/"), key.split("/")
    return len(p) == len(k) and all(a == b or (a == "*" and b != "") for a, b in zip(p, k, strict=True))


@dataclass
class Declaration:
    """One thing a node declared on the session."""

    kind: str  #: publisher, subscriber, queryable or token
    key: str
    handler: Callable[[Any], None] | None = None
    options: dict[str, Any] = field(default_factory=dict)
    undeclared: bool = False
    puts: list[bytes] = field(default_factory=list)  #: publishers: what was put
    #: publishers: `Publisher.has_subscribers()` reads this; nobody listens on a recording session
    matching_status: Any = field(default_factory=lambda: SimpleNamespace(matching=False))

    def undeclare(self) -> None:
        self.undeclared = True

    def put(self, payload: bytes, **_options: Any) -> None:
        assert self.kind == "publisher", self
        self.puts.append(bytes(payload))


@dataclass
class _Payload:
    data: bytes

    def to_bytes(self) -> bytes:
        return self.data


@dataclass
class _Sample:
    """What a subscriber's handler reads of a zenoh.Sample."""

    key_expr: str
    payload: Any


class _Liveliness:
    def __init__(self, session: RecordingSession) -> None:
        self._session = session

    def declare_token(self, key: str, **options: Any) -> Declaration:
        return self._session._declare("token", key, options=options)

    def declare_subscriber(self, key: str, handler: Callable[[Any], None], **options: Any) -> Declaration:
        """Watching liveliness (the driver's peers, sim_bridge's participants): not a key of the graph."""
        return self._session._declare("liveliness_subscriber", key, handler, options)

    def get(self, _key: str, **_options: Any) -> list[Any]:
        return []  # nobody else is on this bus: no service is alive


class RecordingSession:
    """Implements what `runtime.service.Service` and the nodes call on a zenoh.Session, and records every
    declaration. `deliver` hands a message to the matching subscribers' handlers, as Zenoh's threads do."""

    def __init__(self) -> None:
        self.declarations: list[Declaration] = []
        self.closed = False
        self._cond = threading.Condition()

    def _declare(self, kind: str, key: str, handler: Callable[[Any], None] | None = None,
                 options: dict[str, Any] | None = None) -> Declaration:
        assert not self.closed, f"{kind} {key} declared on a closed session"
        declaration = Declaration(kind, str(key), handler, dict(options or {}))
        with self._cond:
            self.declarations.append(declaration)
            self._cond.notify_all()
        return declaration

    # the zenoh.Session API the stack uses
    def declare_publisher(self, key: str, **options: Any) -> Declaration:
        return self._declare("publisher", key, options=options)

    def declare_subscriber(self, key: str, handler: Callable[[Any], None], **options: Any) -> Declaration:
        return self._declare("subscriber", key, handler, options)

    def declare_queryable(self, key: str, handler: Callable[[Any], None], **options: Any) -> Declaration:
        return self._declare("queryable", key, handler, options)

    def liveliness(self) -> _Liveliness:
        return _Liveliness(self)

    def get(self, _key: str, **_options: Any) -> list[Any]:
        return []  # no queryable answers on this bus

    def close(self) -> None:
        self.closed = True

    # for the test
    def keys(self, kind: str) -> list[str]:
        with self._cond:
            return [d.key for d in self.declarations if d.kind == kind]

    def wait_for(self, ready: Callable[[], bool], what: str, alive: Callable[[], bool]) -> None:
        """Block until `ready()` (re-checked on every declaration) while `alive()`; fail after WAIT_S."""
        with self._cond:
            ok = self._cond.wait_for(lambda: ready() or not alive(), timeout=WAIT_S)
        assert ok and ready(), f"gave up waiting for {what}; declared so far: {self._summary()}"

    def has_token(self) -> bool:
        return any(d.kind == "token" for d in self.declarations)

    def subscribers_of(self, key: str) -> list[Declaration]:
        return [d for d in self.declarations if d.kind == "subscriber" and _matches(d.key, key)]

    def deliver(self, key: str, msg: Message) -> None:
        """Encode `msg` and call every handler subscribed to concrete `key` with it."""
        subscribers = self.subscribers_of(key)
        assert subscribers, f"nobody subscribes to {key}"
        data = encode(msg)
        for sub in subscribers:
            assert sub.handler is not None
            sub.handler(_Sample(key, _Payload(data)))

    def _summary(self) -> list[tuple[str, str]]:
        return [(d.kind, d.key) for d in self.declarations]


def _run_until_ready(run: Callable[[], None], service: Service, session: RecordingSession,
                     feed: Sequence[tuple[str, Message]] = ()) -> None:
    """Run `run()` (a node's loop) in a thread; from this thread, deliver each of `feed` once a subscriber
    for its key exists, wait for the liveliness token, then stop the node and join it."""
    failure: list[BaseException] = []

    def target() -> None:
        try:
            run()
        except BaseException as exc:  # re-raised in the test's thread
            failure.append(exc)
        finally:
            with session._cond:
                session._cond.notify_all()

    thread = threading.Thread(target=target, name=f"{service.name}-run", daemon=True)
    thread.start()
    gave_up: AssertionError | None = None
    try:
        for key, msg in feed:
            session.wait_for(lambda k=key: bool(session.subscribers_of(k)), f"a subscriber to {key}", thread.is_alive)
            session.deliver(key, msg)
        session.wait_for(session.has_token, "the liveliness token", thread.is_alive)
    except AssertionError as exc:
        gave_up = exc
    finally:
        service.stopping.set()
        thread.join(WAIT_S)
    assert not thread.is_alive(), f"{service.name} did not stop within {WAIT_S} s of service.stopping"
    if failure:  # the node's own error explains a wait that gave up
        raise failure[0]
    if gave_up is not None:
        raise gave_up


# ---- building each node as its entry point does ------------------------------------------------------------
def _sim_bridge(doc: dict[str, Any], service: Service, session: RecordingSession, mode: str) -> None:
    """sim_bridge/node.py main: `_config(doc, args)`, `SimBridge(config, service)`, `run()`. Rendering is off
    (no GL context, no render thread): the camera publishers are declared per world camera all the same."""
    from sim_bridge import node as sim_node

    doc = copy.deepcopy(doc)
    doc.setdefault("sim_bridge", {})["render"] = False
    args = argparse.Namespace(run_mode=mode, seed=None, duration=None, serves=None, serve_protocol=None)
    config = sim_node._config(doc, args)
    assert config.mode == mode and not config.render
    bridge = sim_node.SimBridge(config, service)
    try:
        cameras = bridge.world.config.cameras.names
        assert cameras, "the world has no cameras"
        assert {k for k in session.keys("publisher") if keys.topic_for(k).key == keys.SIM_CAMERA_FRAME} == {
            keys.camera_frame_key(c) for c in cameras}
        # With `stopping` already set, run() declares the token (ready()), returns from the lockstep wait for
        # the participants at once and never steps the world.
        service.stopping.set()
        bridge.run()
    finally:
        bridge._next_draw._pool.shutdown(wait=True, cancel_futures=True)  # the launcher's draws in flight
        bridge.world.close()


def _wam_driver(doc: dict[str, Any], service: Service, session: RecordingSession, mode: str) -> None:
    """services/wam_driver/node.py main: `DriverNode(config, service, lockstep).run()`; run() opens the
    backend (the sim backend declares its bus traffic in open()) and then declares the token."""
    from services.wam_driver.config import DriverConfig
    from services.wam_driver.node import DriverNode

    config = build(doc, "wam_driver", DriverConfig.from_toml)
    lockstep = is_lockstep(doc, mode)
    node = DriverNode(config, service, lockstep)
    if lockstep:  # open() does not wait for a tick; with `stopping` set, run() returns right after ready()
        service.stopping.set()
        node.run()
        return
    # realtime: open() waits for a first ArmState; deliver one as sim_bridge would, from another thread
    first = ArmState(stamp_ns=0, seq=0, q=np.zeros(7), qd=np.zeros(7), tau_applied=np.zeros(7))
    _run_until_ready(node.run, service, session, feed=[(keys.SIM_WAM_STATE, first)])


def _calibration(camera: str, x_m: float) -> CameraCalibration:
    K = np.array([[300.0, 0.0, 159.5], [0.0, 300.0, 119.5], [0.0, 0.0, 1.0]])
    return CameraCalibration(stamp_ns=0, camera=camera, width=320, height=240, K=K, dist=np.zeros(5),
                             R_CW=np.eye(3), t_CW=np.array([x_m, 0.0, 3.0]))


def _vision(doc: dict[str, Any], service: Service, session: RecordingSession, mode: str) -> None:
    """services/vision/node.py main: `VisionNode(config, service, lockstep).run()`. The sim source
    subscribes to the calibrations, waits for one per camera, then subscribes to the frames and declares
    the token: the calibrations are delivered as sim_bridge publishes them."""
    from services.vision.config import VisionNodeConfig
    from services.vision.node import VisionNode

    config = build(doc, "vision", VisionNodeConfig.from_toml)
    node = VisionNode(config, service, is_lockstep(doc, mode))
    feed = [(keys.camera_calibration_key(c), _calibration(c, 0.5 * i)) for i, c in enumerate(config.cameras)]
    _run_until_ready(node.run, service, session, feed=feed)


def _planner(doc: dict[str, Any], service: Service, session: RecordingSession, mode: str) -> None:
    """services/planner/node.py main: `PlannerNode(*split_config(table), service, lockstep).run()`; it
    declares everything at construction and the token at the start of run()."""
    from services.planner.config import split_config
    from services.planner.node import PlannerNode

    node = PlannerNode(*build(doc, "planner", split_config), service, is_lockstep(doc, mode))
    service.stopping.set()
    node.run()


RUNNERS: dict[str, Callable[[dict[str, Any], Service, RecordingSession, str], None]] = {
    "sim_bridge": _sim_bridge, "wam_driver": _wam_driver, "vision": _vision, "planner": _planner}


def _declared_on(path: Path, name: str, mode: str) -> RecordingSession:
    """Build and drive service `name` from deployment `path` in run mode `mode` on a recording session; the
    service is closed when this returns."""
    participant = graph.service(name)
    assert participant.module.rsplit(".", 1)[-1] == name  # run_node names the service after its module
    doc = load_deployment(path)
    session = RecordingSession()
    service = Service(name, bus_config(doc), session=session)
    try:
        RUNNERS[name](doc, service, session, mode)
    finally:
        service.stopping.set()
        service.close()
    assert session.closed
    tokens = [d for d in session.declarations if d.kind == "token"]
    assert all(t.undeclared for t in tokens), "close() left the liveliness token declared"
    return session


def _assert_declares_the_graph(session: RecordingSession, profile: str, name: str, mode: str) -> None:
    participant = graph.service(name)
    published = session.keys("publisher")
    assert all("*" not in k for k in published), f"{name} publishes on a wildcard key: {published}"
    declared_pub = {keys.topic_for(k).key for k in published}
    declared_sub = {keys.topic_for(k).key for k in session.keys("subscriber")}
    graph_pub, graph_sub = set(participant.publications(profile, mode)), set(participant.subscriptions(profile, mode))
    assert declared_pub == graph_pub, (
        f"{name} ({profile}, {mode}) publishes: not in the graph {sorted(declared_pub - graph_pub)}, "
        f"in the graph but not declared {sorted(graph_pub - declared_pub)}")
    assert declared_sub == graph_sub, (
        f"{name} ({profile}, {mode}) subscribes: not in the graph {sorted(declared_sub - graph_sub)}, "
        f"in the graph but not declared {sorted(graph_sub - declared_sub)}")
    assert session.keys("queryable") == [keys.admin_counters_key(name)]


def test_the_test_builds_every_service_of_the_sim_profile():
    assert set(RUNNERS) == {s.name for s in graph.services_in("sim")}


@pytest.mark.parametrize("mode", graph.RUN_MODES)
@pytest.mark.parametrize("name", [s.name for s in graph.services_in("sim")])
def test_sim_node_declares_exactly_what_the_graph_says(name, mode, monkeypatch):
    monkeypatch.chdir(REPO)  # relative paths in a deployment are relative to the repository
    session = _declared_on(SIM_TOML, name, mode)
    _assert_declares_the_graph(session, "sim", name, mode)
    assert session.keys("token") == [keys.alive_key(name)]


# The lab's services need the real arm and cameras to run: the driver's barrett backend refuses to open
# and vision's capture source needs calibration files and devices. What they declare at construction is
# all they declare on the bus (the barrett backend and the capture source use no bus keys), so the lab
# profile is checked there, without the liveliness token (declared by run()).
def _constructed_on_lab(name: str) -> RecordingSession:
    from services.planner.config import split_config
    from services.planner.node import PlannerNode
    from services.vision.config import VisionNodeConfig
    from services.vision.node import VisionNode
    from services.wam_driver.config import DriverConfig
    from services.wam_driver.node import DriverNode

    doc = load_deployment(LAB_TOML)
    lockstep = is_lockstep(doc, None)
    session = RecordingSession()
    service = Service(name, bus_config(doc), session=session)
    try:
        if name == "wam_driver":
            DriverNode(build(doc, "wam_driver", DriverConfig.from_toml), service, lockstep)
        elif name == "vision":
            VisionNode(build(doc, "vision", VisionNodeConfig.from_toml), service, lockstep)
        else:
            PlannerNode(*build(doc, "planner", split_config), service, lockstep)
    finally:
        service.close()
    return session


@pytest.mark.parametrize("name", [s.name for s in graph.services_in("lab")])
def test_lab_node_declares_at_construction_what_the_graph_says(name, monkeypatch):
    monkeypatch.chdir(REPO)
    doc = load_deployment(LAB_TOML)
    mode = "lockstep" if is_lockstep(doc, None) else "realtime"
    _assert_declares_the_graph(_constructed_on_lab(name), "lab", name, mode)


# ---- the graph itself ------------------------------------------------------------------------------------
@pytest.mark.parametrize("key", [t.key for t in keys.TOPICS])
def test_every_key_has_a_publisher(key):
    if key in graph.PER_SERVICE_KEYS:  # the counters queryable: every service answers it (graph docstring)
        assert graph.publisher_names(key) == ["every service"]
        return
    assert graph.publishers_of(key), f"{key} is in interfaces.keys.TOPICS but nobody in the graph publishes it"


@pytest.mark.parametrize("mode", graph.RUN_MODES)
@pytest.mark.parametrize("profile", graph.PROFILES)
def test_every_subscription_has_a_publisher_in_the_same_profile_and_mode(profile, mode):
    def published(key: str) -> bool:
        return any(profile in p.profiles and link.active(profile, mode) for p, link in graph.publishers_of(key))

    orphans = [(s.name, key) for s in (*graph.services_in(profile), graph.OPERATOR)
               for key in s.subscriptions(profile, mode)
               if not published(key) and (profile, key) not in graph.KNOWN_GAPS]
    assert not orphans, f"{profile}, {mode}: subscriptions nobody publishes: {orphans}"


def test_the_known_gaps_are_real_gaps():
    for (profile, key), why in graph.KNOWN_GAPS.items():
        assert why and any(key in s.subscriptions(profile, m)
                           for s in graph.services_in(profile) for m in graph.RUN_MODES)
        assert not any(p.publications(profile, m) and key in p.publications(profile, m)
                       for p in graph.services_in(profile) for m in graph.RUN_MODES)


def test_lockstep_participants_are_what_sim_bridge_accepts_in_wait_for():
    from sim_bridge.config import SimBridgeConfig

    accepted = set()
    for name in [s.name for s in graph.SERVICES] + [graph.OPERATOR.name, graph.ROUTER]:
        try:
            SimBridgeConfig(wait_for=(name,))
        except ValueError:
            continue
        accepted.add(name)
    assert accepted == set(graph.LOCKSTEP_PARTICIPANTS)
    SimBridgeConfig(mode="lockstep", wait_for=graph.LOCKSTEP_PARTICIPANTS)  # all of them at once
    # sim_bridge runs only in sim: whoever it waits for must run there too
    assert set(graph.LOCKSTEP_PARTICIPANTS) <= {s.name for s in graph.services_in("sim")}


def test_the_lab_runs_no_sim_bridge():
    assert "sim_bridge" not in {s.name for s in graph.services_in("lab")}
    assert "sim_bridge" in {s.name for s in graph.services_in("sim")}
