"""What every service process shares: the session, its liveliness token, decoding subscribers that count
and drop bad input, counting publishers, a counters queryable, structured logs and a clean stop.

A node builds one `Service`, declares its subscribers and publishers, then runs its loop until
`service.stopping` is set (SIGINT or SIGTERM); `close()` removes the token and closes the session, so
`tt up` and tests see the service leave within the 2 s that a stop may take.
"""

from __future__ import annotations

import contextlib
import ctypes
import gc
import logging
import os
import signal
import sys
import threading
import time
from collections import Counter
from collections.abc import Callable
from pathlib import Path
from typing import Any

import zenoh

from interfaces.codec import DecodeError, FlatCodec, Message, encode
from interfaces.keys import ALIVE, admin_counters_key, alive_key, decode
from interfaces.messages import ServiceCounters
from runtime.bus import open_session
from runtime.bus_config import BusConfig
from runtime.credentials import CredentialsError


class _KeyValueFormatter(logging.Formatter):
    """One line per record: time, level, service, message, then key=value fields."""

    def format(self, record: logging.LogRecord) -> str:
        fields = getattr(record, "fields", {})
        extra = "".join(f" {k}={v}" for k, v in fields.items())
        stamp = time.strftime("%H:%M:%S", time.localtime(record.created)) + f".{int(record.msecs):03d}"
        return f"{stamp} {record.levelname.lower():5s} {record.name}: {record.getMessage()}{extra}"


def make_logger(service: str, level: int = logging.INFO) -> logging.Logger:
    log = logging.getLogger(service)
    if not log.handlers:
        handler = logging.StreamHandler(sys.stderr)
        handler.setFormatter(_KeyValueFormatter())
        log.addHandler(handler)
        log.propagate = False
    log.setLevel(level)
    return log


#: `Service.warning_limited`: lines of one kind that may go out at once, and how many a second after that.
LOG_BURST = 5
LOG_PER_S = 2.0


#: Zenoh network threads that have run a direct handler (`Service.subscribe(direct=True)`) and keep their
#: Python thread state: see `keep_thread_state`.
_KEPT_THREAD_STATES: set[int] = set()


def keep_thread_state() -> None:
    """On a thread that Python did not start (a Zenoh network thread), zenoh's binding creates a Python thread
    state for each callback and destroys it afterwards; in CPython 3.11 that maps and unmaps the state's frame
    stack every time (a bus pair at 500 Hz: 8.6 % of a core against 5.9 % when kept). One PyGILState_Ensure
    more, never released, keeps the state for the thread's life. Called with the GIL held (in a callback),
    first thing in every direct handler (Service.subscribe(direct=True), subscribe_payloads(direct=True))."""
    ident = threading.get_ident()
    if ident not in _KEPT_THREAD_STATES:
        _KEPT_THREAD_STATES.add(ident)
        ctypes.pythonapi.PyGILState_Ensure()


def freeze_heap() -> None:
    """Collect once and move everything alive (modules, models, the node) out of the collector's reach.

    A service's heap after start-up holds ~100,000 objects (MuJoCo, Pinocchio, Zenoh, numpy), and a full
    collection of it takes ~80 ms: in realtime the cyclic collector's occasional full pass stalled the
    world loop past its 10 ms slip limit and made the driver miss deadlines. After gc.freeze() a full pass
    scans only what was made since, and nothing changes but when memory of cycles is freed."""
    gc.collect()
    gc.freeze()


def counter_name(key: str, what: str) -> str:
    """Counter names are key chunks joined by '_' (they travel as msgpack map keys that must be names)."""
    return key.replace("/", "_").replace("*", "any") + "_" + what


class Publisher:
    """Encodes and puts messages on one key, counting them.

    The put and its count happen under the publisher's lock, which a counters reply holds too (see
    `Service._on_counters_query`): a count is then never one behind a message already on its way.

    A message that no subscriber matches is counted but neither encoded nor put (Zenoh would drop it at
    once anyway): a matching listener keeps `wanted()` current at no cost per put, and a put that the
    listener says nobody wants asks Zenoh's matching status itself first (~0.5 us, against ~2-10 us of
    encoding), so a subscriber that has just appeared gets what it would have got before.
    """

    def __init__(self, service: Service, key: str, *, block: bool) -> None:
        congestion = zenoh.CongestionControl.BLOCK if block else zenoh.CongestionControl.DROP
        self._pub = service.session.declare_publisher(key, congestion_control=congestion)
        self._service = service
        self._count = counter_name(key, "out")
        self.lock = threading.Lock()
        self._matching = True  # until the listener says otherwise (a session without one: always put)
        self._listener: Any = None
        declare = getattr(self._pub, "declare_matching_listener", None)
        if declare is not None:  # on the bus thread: a bool to set needs no Python thread of its own
            self._listener = declare(zenoh.handlers.Callback(self._on_matching, indirect=False))
            self._matching = self._matched()
        service._publishers.append(self)

    def _on_matching(self, status: Any) -> None:
        self._matching = bool(status.matching)

    def _matched(self) -> bool:
        status = getattr(self._pub, "matching_status", None)
        return True if status is None else bool(status.matching)

    def wanted(self) -> bool:
        """Whether a subscriber matches (as the matching listener last said): a caller whose message is costly
        to build may skip building it when not; `put` skips its encoding by itself."""
        return self._matching

    def put(self, msg: Message) -> None:
        if not self._matching and not self._matched():
            with self.lock:
                self._service.count(self._count)  # published, to nobody: counted as before
            return
        payload = encode(msg)
        with self.lock:
            self._pub.put(payload)
            self._service.count(self._count)

    def put_packed(self, codec: FlatCodec, *values: Any) -> None:
        """`put(codec.cls(*values))` without building the message: `codec.pack` gives the same payload (and
        refuses the same values, with the construction's FieldError)."""
        if not self._matching and not self._matched():
            with self.lock:
                self._service.count(self._count)  # published, to nobody: counted as before
            return
        payload = codec.pack(*values)
        with self.lock:
            self._pub.put(payload)
            self._service.count(self._count)

    def has_subscribers(self) -> bool:
        """Whether a subscriber is reachable: a lockstep publisher must not talk before anyone listens."""
        matched = self._matched()
        self._matching = matched or self._matching
        return matched


class LivelinessWatch:
    """Which services hold their liveliness token, from a liveliness subscriber (pushed, with history): a
    token appears when its service is ready and goes within milliseconds of its process's end (kill -9
    included). Asking with a liveliness get instead came back empty now and then on a loaded machine, and
    then a service that was there looked gone. `changed` is set on every change."""

    def __init__(self, session: Any, service: Service | None = None) -> None:
        self._present: set[str] = set()
        self._lock = threading.Lock()
        self.changed = threading.Event()
        self._subscriber: Any = None
        liveliness = getattr(session, "liveliness", None)
        declare = None if liveliness is None else getattr(liveliness(), "declare_subscriber", None)
        self.watching = declare is not None
        if not self.watching:  # a session that cannot watch tokens (a test's recording session): say so
            if service is not None:
                service.warning("cannot watch liveliness tokens on this session: every service taken as present")
            return
        self._subscriber = declare(ALIVE, self._on_token, history=True)

    def _on_token(self, sample: zenoh.Sample) -> None:
        name = str(sample.key_expr).rsplit("/", 1)[-1]
        with self._lock:
            if sample.kind == zenoh.SampleKind.DELETE:
                self._present.discard(name)
            else:
                self._present.add(name)
        self.changed.set()

    def alive(self, name: str) -> bool:
        if not self.watching:
            return True
        with self._lock:
            return name in self._present

    def present(self) -> set[str]:
        with self._lock:
            return set(self._present)

    def close(self) -> None:
        if self._subscriber is not None:
            with contextlib.suppress(zenoh.ZError):  # already gone with the session
                self._subscriber.undeclare()
            self._subscriber = None


class Service:
    """One process on the bus."""

    def __init__(self, name: str, bus: BusConfig, log_level: int = logging.INFO,
                 session: zenoh.Session | None = None) -> None:
        """`session`: an open session to use instead of opening one from `bus` (a test's recording session)."""
        self.name = name
        self.log = make_logger(name, log_level)
        self.stopping = threading.Event()
        self._counters: Counter[str] = Counter()
        self._lock = threading.Lock()
        self._log_buckets: dict[str, tuple[float, float, int]] = {}  # warning_limited: kind -> (tokens, t, suppressed)
        self._declared: list[Any] = []
        self._publishers: list[Publisher] = []
        self.session = open_session(bus, name) if session is None else session
        self._declared.append(self.session.declare_queryable(admin_counters_key(name), self._on_counters_query))
        self._token: zenoh.LivelinessToken | None = None
        # from the start: its tokens arrive a moment after it is declared, and is_alive must not miss them
        self._watch = LivelinessWatch(self.session, self)

    # ---- lifecycle -------------------------------------------------------------------------------------
    def ready(self, **fields: Any) -> None:
        """Declare the liveliness token tt/alive/<name>: the service is up and serving."""
        self._token = self.session.liveliness().declare_token(alive_key(self.name))
        self.info("ready", **fields)

    def install_signal_handlers(self) -> None:
        """SIGINT and SIGTERM set `stopping`; the node's loop then ends and `close()` runs."""
        def on_signal(signum: int, _frame: Any) -> None:
            self.info("stopping", signal=signal.Signals(signum).name)
            self.stopping.set()

        signal.signal(signal.SIGINT, on_signal)
        signal.signal(signal.SIGTERM, on_signal)

    def close(self) -> None:
        if self._token is not None:
            self._token.undeclare()
            self._token = None
        for entity in self._declared:
            with contextlib.suppress(zenoh.ZError):  # already gone with a closing session
                entity.undeclare()
        self._declared.clear()
        self._watch.close()
        self.session.close()
        self.info("stopped", **self.counters())

    # ---- traffic ---------------------------------------------------------------------------------------
    def publisher(self, key: str, *, block: bool = False) -> Publisher:
        """`block=True` for lockstep traffic, which must never be dropped under load."""
        return Publisher(self, key, block=block)

    def subscribe(self, key: str, handler: Callable[[str, Any], None], *, direct: bool = False,
                  decoder: Callable[[bytes], Any] | None = None) -> None:
        """Call `handler(key, message)` for every valid message on `key` (wildcards allowed).

        A payload that does not decode is dropped, counted and logged with its key and the reason; an
        exception in the handler is counted and logged. Neither ends the process.

        direct: run the handler on the Zenoh network thread that received the sample instead of handing it
        to zenoh-python's callback thread (zenoh.handlers.Callback(indirect=False)): one thread wake-up less
        per message, for a realtime handler that is short and never waits long (it holds up that link's
        other messages meanwhile). The network threads have the process's realtime priority (run_node).

        decoder: what turns the payload into what the handler gets, instead of `decode(key, ...)`, for an
        exact key (e.g. `FlatCodec(ArmState).unpack`: the same checks, the values without a Message); it
        raises DecodeError as decode does, counted and logged the same way.
        """
        if decoder is not None and "*" in key:
            raise ValueError(f"subscribe({key!r}): a decoder is for an exact key")
        count_in, count_bad = counter_name(key, "in"), counter_name(key, "decode_errors")
        exact = "*" not in key  # then every sample's key is `key`: no KeyExpr to turn into a str per sample

        def on_sample(sample: zenoh.Sample) -> None:
            if direct:
                keep_thread_state()
            sample_key = key if exact else str(sample.key_expr)
            try:
                payload = sample.payload.to_bytes()
                msg = decode(sample_key, payload) if decoder is None else decoder(payload)
            except DecodeError as exc:
                self.count(count_bad)
                self.warning_limited(count_bad, "dropped a malformed message", key=sample_key, reason=exc.reason)
                return
            self.count(count_in)
            try:
                handler(sample_key, msg)
            except Exception as exc:  # a bug in one handler must not take the process down
                self.count("handler_errors")
                self.log.exception("handler failed", extra={"fields": {"key": sample_key, "error": repr(exc)}})

        callback = zenoh.handlers.Callback(on_sample, indirect=False) if direct else on_sample
        self._declared.append(self.session.declare_subscriber(key, callback))

    def subscribe_payloads(self, key: str, handler: Callable[[str, bytes], None], *, direct: bool = False) -> None:
        """Like `subscribe`, but the handler gets the raw payload and decodes it itself: for large
        messages (camera frames) whose consumer checks them further and should unpack them once. direct: as
        for `subscribe`."""
        count_in = counter_name(key, "in")

        def on_sample(sample: zenoh.Sample) -> None:
            if direct:
                keep_thread_state()
            self.count(count_in)
            try:
                handler(str(sample.key_expr), sample.payload.to_bytes())
            except Exception as exc:
                self.count("handler_errors")
                self.log.exception("handler failed", extra={"fields": {"key": str(sample.key_expr),
                                                                       "error": repr(exc)}})

        callback = zenoh.handlers.Callback(on_sample, indirect=False) if direct else on_sample
        self._declared.append(self.session.declare_subscriber(key, callback))

    def subscribe_ring(self, key: str, capacity: int) -> RingSubscription:
        """The newest `capacity` payloads on `key`, kept by Zenoh itself until taken (`take()`): no Python runs
        per message, for a fast stream that its consumer reads only now and then (the planner takes the
        driver's 500 Hz arm states at each 60 Hz observation). Older payloads beyond `capacity` are dropped."""
        subscription = RingSubscription(self, key, self.session.declare_subscriber(
            key, zenoh.handlers.RingChannel(capacity)))
        self._declared.append(subscription.subscriber)
        return subscription

    # ---- counters and logs -----------------------------------------------------------------------------
    def is_alive(self, service: str) -> bool:
        """Whether `service` holds its liveliness token tt/alive/<service> (the service's LivelinessWatch)."""
        return self._watch.alive(service)

    def count(self, name: str, n: int = 1) -> None:
        with self._lock:
            self._counters[name] += n

    def counters(self) -> dict[str, int]:
        with self._lock:
            return dict(self._counters)

    def _on_counters_query(self, query: zenoh.Query) -> None:
        """Reply with the counters, read and sent while no publisher is between a put and its count and
        none puts: a subscriber that gets this reply over the same link as the messages (tt record) has
        then received exactly the `<key>_out` messages it counts, less any that were lost."""
        with contextlib.ExitStack() as held:
            for publisher in list(self._publishers):  # always in the same order: no two replies deadlock
                held.enter_context(publisher.lock)
            reply = ServiceCounters(stamp_ns=time.time_ns(), service=self.name, counters=self.counters())
            query.reply(admin_counters_key(self.name), encode(reply))

    def info(self, message: str, **fields: Any) -> None:
        self.log.info(message, extra={"fields": fields})

    def warning(self, message: str, **fields: Any) -> None:
        self.log.warning(message, extra={"fields": fields})

    def warning_limited(self, kind: str, message: str, **fields: Any) -> None:
        """A warning that may come once per bad message (a flood of them): at most LOG_BURST lines, then
        LOG_PER_S a second, per `kind`; the next line that goes out says how many were suppressed."""
        now = time.monotonic()
        with self._lock:
            tokens, last, suppressed = self._log_buckets.get(kind, (float(LOG_BURST), now, 0))
            tokens = min(float(LOG_BURST), tokens + (now - last) * LOG_PER_S)
            if tokens < 1.0:
                self._log_buckets[kind] = (tokens, now, suppressed + 1)
                return
            self._log_buckets[kind] = (tokens - 1.0, now, 0)
        if suppressed:
            fields = {**fields, "suppressed": suppressed}
        self.log.warning(message, extra={"fields": fields})


def query_counters(session: zenoh.Session, service: str, timeout_s: float = 2.0) -> dict[str, int]:
    """Ask a running service for its counters (what `tt counters <service>` prints)."""
    for reply in session.get(admin_counters_key(service), timeout=timeout_s):
        if reply.ok is not None:
            msg = decode(str(reply.ok.key_expr), reply.ok.payload.to_bytes())
            return dict(msg.counters)
    raise TimeoutError(f"no reply from service {service!r} within {timeout_s} s")


class RingSubscription:
    """What `Service.subscribe_ring` returns: the payloads that came since the last `take()`, oldest first."""

    def __init__(self, service: Service, key: str, subscriber: Any) -> None:
        self.subscriber = subscriber
        self._service = service
        self._count_in = counter_name(key, "in")

    def take(self) -> list[bytes]:
        payloads = []
        while (sample := self.subscriber.try_recv()) is not None:
            payloads.append(sample.payload.to_bytes())
        if payloads:
            self._service.count(self._count_in, len(payloads))
        return payloads


def set_thread_priority(priority: int) -> str | None:
    """Put the calling thread (and the threads it starts from now on) on Linux's SCHED_FIFO scheduler at
    `priority`, or back on the normal one with 0. Returns why the OS refused, or None."""
    policy = os.SCHED_FIFO if priority > 0 else os.SCHED_OTHER
    try:
        os.sched_setscheduler(0, policy, os.sched_param(priority))
    except (PermissionError, OSError, AttributeError) as exc:
        return f"{type(exc).__name__}: {exc}"
    return None


def run_node(name: str, description: str, argv: list[str] | None,
             make_config: Callable[..., Any],
             make_node: Callable[[Any, Service, bool], Any],
             errors: tuple[type[BaseException], ...] = (RuntimeError,),
             add_arguments: Callable[[Any], None] | None = None) -> int:
    """The entry point every service shares: flags, the deployment file (a bad one stops the process
    before anything starts, exit 2), the bus session, signal handling, `node.run()`, a clean close.
    An expected failure (`errors`) is logged and exits 1. `add_arguments(parser)` adds a node's own
    flags; `make_config(doc)` (or `make_config(doc, args)` when it has any) builds its config. SIGUSR1 prints
    every thread's stack to stderr (a stuck service shows where it waits)."""
    import argparse
    import faulthandler
    import signal

    from runtime.bus_config import add_bus_arguments, bus_from_arguments
    from runtime.deployment import (
        DEFAULT_CONFIG,
        ConfigError,
        add_run_mode_argument,
        bus_config,
        is_lockstep,
        load_deployment,
        realtime_priority,
    )

    parser = argparse.ArgumentParser(prog=f"python -m {name}", description=description)
    parser.add_argument("--config", type=Path, default=DEFAULT_CONFIG, help="deployment TOML")
    add_bus_arguments(parser)
    add_run_mode_argument(parser)
    if add_arguments is not None:
        add_arguments(parser)
    args = parser.parse_args(argv)
    service_name = name.rsplit(".", 1)[-1]
    try:
        doc = load_deployment(args.config)
        bus = bus_from_arguments(bus_config(doc), args)
        config = make_config(doc, args) if add_arguments is not None else make_config(doc)
        lockstep = is_lockstep(doc, args.run_mode)
        priority = realtime_priority(doc, service_name)
    except ConfigError as exc:
        print(f"{service_name}: {exc}", file=sys.stderr)
        return 2
    faulthandler.register(signal.SIGUSR1, all_threads=True)  # `kill -USR1 <pid>`: where is a stuck service?
    log = make_logger(service_name)
    if not lockstep and priority > 0:  # before the session: the bus threads inherit the priority
        refusal = set_thread_priority(priority)
        log.log(logging.WARNING if refusal else logging.INFO, f"realtime priority {priority}: "
                + (f"refused ({refusal}); running on the normal scheduler" if refusal else "on"))
    try:
        service = Service(service_name, bus)
    except (CredentialsError, ConnectionError) as exc:
        print(f"{service_name}: {exc}", file=sys.stderr)
        return 2
    service.install_signal_handlers()
    try:
        node = make_node(config, service, lockstep)
        freeze_heap()
        node.run()
    except errors as exc:
        service.log.error(str(exc))
        return 1
    finally:
        service.close()
    return 0
