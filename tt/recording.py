"""Recordings of the bus as MCAP files, and the video `tt up` renders from one.

Format (tools outside this repository read it: keep it as it is):

- One MCAP channel per concrete Zenoh key: topic = the key (`tt/sim/wam/state`,
  `tt/sim/camera/cam_left/frame`), `message_encoding = "msgpack"`.
- Each channel's schema: `name` = the message type (`Message.TYPE`, e.g. "ArmState"),
  `encoding = "jsonschema"`, `data` = the JSON schema of its fields (interfaces/json_schema.py).
- A message's data is the payload exactly as it came off the bus, never re-encoded;
  `log_time` = wall-clock receive time [ns], `publish_time` = the message's `stamp_ns` (sim time in
  simulation), `sequence` = its number on the channel. `interfaces.keys.decode(topic, data)` gives the
  message back.
- A payload that does not decode is recorded all the same, as received (a replay must give the receivers
  what they got), with `publish_time` = 0, and counted (`undecodable` in the "tt.counts" metadata).
- Metadata "tt": the deployment file, run mode, git commit (if known), command line and subscribed keys;
  metadata "tt.counts", written at the end: per key, a JSON object with `recorded`, `undecodable` and
  `published` (the publisher's own count over the same interval, null if unknown). The summary has
  mcap's statistics (message count per channel).

Why a writer thread: Zenoh delivers samples on its network threads, and a realtime publisher drops what
it cannot send, so the callbacks only put (key, payload, receive time) on an unbounded queue; decoding,
the MCAP writer and compression run in one thread behind it, which polls the queue (a blocked reader
would be woken by every put). The cost, at the 2,500 messages/s of the default keys: about 0.2 of a
core, a fifth of it Zenoh's own receive path, the rest about evenly the Python callbacks and the decoding
and writing (docs/results.md).

Checking for loss: the recorder compares what it got with the publishers' own `<key>_out` counters
(runtime.service counters, queried on tt/admin/<service>/counters) over exactly the recorded interval.
A counters query goes to each publishing service at the start and at the end. The service reads its
counters and sends the reply while none of its publishers is between a put and its count
(runtime/service.py); the reply comes back over the link that its messages come on (not consolidated: that
would hold it back until the query ends); and the recorder's callbacks run on the network thread that
delivers both, so the reply's mark lands in the queue right after the messages it counts. Between a
service's start and end marks its keys are written; before and after, they are counted (`early`, `late`)
and dropped: the file holds exactly the interval that is compared. A service that was not on the bus at
the start had published nothing (counted from 0); one that is gone at the end leaves its keys unchecked.
tests/integration/test_recorder_counts.py holds a recording cut out of a running 500 Hz stream to this.

The video: rendering costs about as much CPU as the whole stack can spare on 2 cores, so `tt up` renders
after the stack has stopped: `render_video` poses the scene from the recorded arm states, ball truths and
outcomes, one frame per 1/fps of sim time, from the spectator camera.
"""

from __future__ import annotations

import fnmatch
import json
import math
import queue
import re
import struct
import subprocess
import threading
import time
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, TYPE_CHECKING, Any

import numpy as np
from mcap.exceptions import McapError
from mcap.reader import NonSeekingReader, make_reader
from mcap.writer import CompressionType, Writer

from interfaces import graph, keys
from interfaces.codec import DecodeError, Message
from interfaces.json_schema import schema_bytes
from interfaces.messages import ArmState, BallTruth, Outcome
from runtime.service import counter_name

if TYPE_CHECKING:
    import zenoh
    from mcap.records import Channel, Schema
    from mcap.records import Message as McapMessage

    from sim_bridge.world import WorldConfig

RECORDING_FILE = "recording.mcap"
VIDEO_FILE = "up.mp4"
MESSAGE_ENCODING = "msgpack"
SCHEMA_ENCODING = "jsonschema"
METADATA = "tt"
COUNTS_METADATA = "tt.counts"
LIBRARY = "tt-stack tt/recording.py"
#: Keys that carry no puts to record: the counters are a queryable (a get and its replies).
NOT_RECORDED = (keys.ADMIN_COUNTERS,)
_GLOB = re.compile(r"[*?\[]")
#: The writer thread looks at its queue this often [s] when it has found it empty.
WRITER_POLL_S = 0.005
_SERVICES = frozenset(s.name for s in graph.SERVICES)


# ---- which keys ---------------------------------------------------------------------------------------
def recordable_keys() -> list[str]:
    """Every key of interfaces.keys.TOPICS that carries puts, in table order."""
    return [t.key for t in keys.TOPICS if t.key not in NOT_RECORDED]


def select_keys(patterns: Sequence[str] | None = None, frames: bool = False) -> list[str]:
    """The key expressions to subscribe to.

    No patterns: every recordable key but the camera frames (60 Hz images, 230 KB each at 320x240:
    `frames=True` adds them). A pattern is glob-like over the keys of TOPICS (`tt/sim/*`, `*/state`);
    a broad glob leaves the frames out unless `frames` is set, a pattern that is a key itself
    (`tt/sim/camera/*/frame`, `tt/sim/camera/cam_left/frame`) is taken as it is. ValueError for a pattern
    that selects nothing.
    """
    table = recordable_keys()
    if not patterns:
        return [k for k in table if frames or k != keys.SIM_CAMERA_FRAME]
    chosen: list[str] = []
    for pattern in patterns:
        if pattern in table or (not _GLOB.search(pattern) and _is_key(pattern)):
            found = [pattern]
        else:
            found = [k for k in table if fnmatch.fnmatchcase(k, pattern) and (frames or k != keys.SIM_CAMERA_FRAME)]
        if not found:
            raise ValueError(f"--keys {pattern!r} selects no key; the keys are: {', '.join(table)}"
                             + ("" if frames else " (camera frames only with --frames)"))
        chosen += [k for k in found if k not in chosen]
    return chosen


def _is_key(key: str) -> bool:
    try:
        topic = keys.topic_for(key)
    except KeyError:
        return False
    return topic.key not in NOT_RECORDED


def publisher_services(key: str) -> tuple[str, ...]:
    """The services that publish `key` (a table key or a concrete one), from interfaces/graph.py."""
    table_key = keys.topic_for(key).key
    return tuple(sorted({p.name for p, _ in graph.publishers_of(table_key) if p.name in _SERVICES}))


def git_commit(repo: Path | None = None) -> str:
    """The checkout's commit ('' when git or the repository is not there), for the metadata."""
    repo = repo or Path(__file__).resolve().parent.parent
    try:
        out = subprocess.run(["git", "-C", str(repo), "rev-parse", "HEAD"], capture_output=True, text=True,
                             timeout=5)
    except (OSError, subprocess.SubprocessError):
        return ""
    return out.stdout.strip() if out.returncode == 0 else ""


# ---- the recorder ---------------------------------------------------------------------------------------
@dataclass
class KeyStats:
    """What the recorder did with one concrete key."""

    message: str  #: the message type
    recorded: int = 0  #: written to the file (undecodable ones included)
    undecodable: int = 0  #: of those, payloads that did not decode
    bytes: int = 0  #: payload bytes written
    early: int = 0  #: received before its publishers' start mark (not written)
    late: int = 0  #: received after their end mark (not written)
    first_stamp_ns: int | None = None  #: publish_time span of the decodable ones [ns]
    last_stamp_ns: int | None = None


@dataclass(frozen=True)
class KeyCheck:
    """One key's count against its publishers' counters over the recorded interval."""

    key: str
    message: str
    recorded: int
    undecodable: int
    published: int | None  #: None: a publisher did not answer at the start or the end (unchecked)

    @property
    def missing(self) -> int | None:
        return None if self.published is None else self.published - self.recorded


@dataclass(frozen=True)
class _Mark:
    """A position in the queue: a service's counters at `phase` ("start"/"end"); service None: the gate
    of the keys that no service publishes."""

    phase: str
    service: str | None
    counters: dict[str, int] | None  #: None: the service did not answer (not on the bus)


_STOP = object()


class Recorder:
    """Payloads in (from any thread), one MCAP file out; `attach` feeds it from a Zenoh session.

    A key is written only between its publishers' start and end marks: `mark_start`/`mark_end` take them
    from the bus with the publishers' counters, `start`/`end` set them by hand, `open_all` opens every key
    without counters (a recorder fed by hand). `duration_s`: `window_over` is set once the newest stamp on
    a periodic key (one with a rate in TOPICS) is that much sim time past the first one written.
    """

    def __init__(self, path: Path, metadata: dict[str, str] | None = None, duration_s: float | None = None,
                 compression: CompressionType = CompressionType.ZSTD) -> None:
        if duration_s is not None and not (math.isfinite(duration_s) and duration_s > 0):
            raise ValueError(f"recording duration must be a positive number of seconds, got {duration_s}")
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file: IO[bytes] = self.path.open("wb")
        self._writer = Writer(self._file, compression=compression)
        self._writer.start(profile="", library=LIBRARY)
        self._writer.add_metadata(METADATA, {k: str(v) for k, v in (metadata or {}).items()})
        self._duration_ns = None if duration_s is None else round(duration_s * 1e9)
        self.window_over = threading.Event()
        self.stats: dict[str, KeyStats] = {}
        self.marks: dict[tuple[str, str | None], dict[str, int] | None] = {}
        self.error: BaseException | None = None  #: what stopped the writer, if anything
        self.max_backlog = 0  #: longest queue the writer thread found (sampled), for the report
        self._queue: queue.SimpleQueue[Any] = queue.SimpleQueue()
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, tuple[int, type[Message] | None, tuple[str, ...], bool]] = {}
        self._open: set[str | None] = set()  # services (None: the others) whose keys are being written
        self._closed: set[str | None] = set()
        self._first_ns: int | None = None
        #: the sim time of the window comes from the periodic keys, if any is recorded
        self._periodic_subscribed = True
        self.key_exprs: list[str] = []  #: what `attach` subscribed to (keys counted but never received count)
        self._subscribers: list[Any] = []
        self._done = False
        self._thread = threading.Thread(target=self._run, name="recorder", daemon=True)
        self._thread.start()

    # ---- feeding (any thread) ---------------------------------------------------------------------------
    def on_payload(self, key: str, payload: bytes, log_time_ns: int | None = None) -> None:
        """One payload as received on `key`; only enqueues."""
        self._queue.put((key, payload, time.time_ns() if log_time_ns is None else log_time_ns))

    def start(self, service: str | None, counters: dict[str, int] | None) -> None:
        """From here on, record `service`'s keys; `counters`: its counters at this point (None: not there)."""
        self._queue.put(_Mark("start", service, counters))

    def end(self, service: str | None, counters: dict[str, int] | None) -> None:
        """From here on, record no more of `service`'s keys."""
        self._queue.put(_Mark("end", service, counters))

    def open_all(self) -> None:
        """Record every key from now on, without counters (unit tests, a recorder fed by hand)."""
        for service in (*_SERVICES, None):
            self.start(service, None)

    # ---- the bus ---------------------------------------------------------------------------------------
    def attach(self, session: zenoh.Session, key_exprs: Iterable[str]) -> None:
        """Subscribe to `key_exprs`. The callbacks run on Zenoh's network thread (no hop to a Python
        thread of its own per subscriber), so that they and the counters replies keep the link's order."""
        import zenoh

        put = self._queue.put

        def on_sample(sample: zenoh.Sample) -> None:
            put((str(sample.key_expr), sample.payload.to_bytes(), time.time_ns()))

        def on_key(key: str) -> Callable[[zenoh.Sample], None]:
            return lambda sample: put((key, sample.payload.to_bytes(), time.time_ns()))

        key_exprs = list(key_exprs)
        self.key_exprs += key_exprs
        self._periodic_subscribed = any(_is_key(k) and keys.topic_for(k).rate_hz is not None for k in self.key_exprs)
        for key in key_exprs:
            handler = on_sample if _GLOB.search(key) else on_key(key)  # a concrete key needs no str() per sample
            self._subscribers.append(session.declare_subscriber(key, zenoh.handlers.Callback(handler, indirect=False)))

    def detach(self) -> None:
        """End the subscriptions (what arrives after this is not seen at all)."""
        while self._subscribers:
            self._subscribers.pop().undeclare()

    def mark_start(self, session: zenoh.Session, services: Iterable[str], timeout_s: float = 2.0) -> None:
        self._mark(session, services, "start", timeout_s)

    def mark_end(self, session: zenoh.Session, services: Iterable[str], timeout_s: float = 2.0) -> None:
        self._mark(session, services, "end", timeout_s)

    def _mark(self, session: zenoh.Session, services: Iterable[str], phase: str, timeout_s: float) -> None:
        """Ask each service for its counters and mark the queue where each reply arrived (see the module
        docstring); then mark the keys that no service publishes. Returns when every query is done."""
        import zenoh

        pending: list[threading.Event] = []
        for service in sorted(set(services)):
            done = threading.Event()
            answered: list[bool] = []

            def on_reply(reply: zenoh.Reply, service: str = service, answered: list[bool] = answered) -> None:
                if reply.ok is None or answered:
                    return
                try:
                    msg = keys.decode(str(reply.ok.key_expr), reply.ok.payload.to_bytes())
                except DecodeError:
                    return
                answered.append(True)
                self._queue.put(_Mark(phase, service, dict(msg.counters)))

            def on_done(service: str = service, answered: list[bool] = answered, done: threading.Event = done) -> None:
                if not answered:
                    self._queue.put(_Mark(phase, service, None))
                done.set()

            # no consolidation: the default holds a reply back until the query is done, and the marker
            # must go in where the reply arrived
            session.get(keys.admin_counters_key(service),
                        zenoh.handlers.Callback(on_reply, on_done, indirect=False),
                        consolidation=zenoh.ConsolidationMode.NONE, timeout=timeout_s)
            pending.append(done)
        for done in pending:
            done.wait(timeout_s + 2.0)
        self._queue.put(_Mark(phase, None, None))

    # ---- the writer thread -----------------------------------------------------------------------------
    def _run(self) -> None:
        n = 0
        while True:
            try:
                item = self._queue.get_nowait()
            except queue.Empty:
                # polled, not a blocking get: a blocked reader is woken by every put, thousands of times a
                # second, and the callbacks on Zenoh's threads would pay for it
                time.sleep(WRITER_POLL_S)
                continue
            if item is _STOP:
                return
            n += 1
            if n % 512 == 0:
                self.max_backlog = max(self.max_backlog, self._queue.qsize())
            if isinstance(item, _Mark):
                self._on_mark(item)
                continue
            if self.error is None:
                try:
                    self._write(*item)
                except Exception as exc:  # a full disk must not kill the thread that drains the queue
                    self.error = exc

    def _on_mark(self, mark: _Mark) -> None:
        self.marks[(mark.phase, mark.service)] = mark.counters
        if mark.phase == "start" and mark.service not in self._closed:
            self._open.add(mark.service)
        elif mark.phase == "end":
            self._open.discard(mark.service)
            self._closed.add(mark.service)

    def _channel(self, key: str) -> tuple[int, type[Message] | None, tuple[str, ...], bool]:
        if key not in self._channels:
            try:
                topic = keys.topic_for(key)
                cls: type[Message] | None = topic.message
                services = publisher_services(key)
                periodic = topic.rate_hz is not None
            except KeyError:  # subscribed by a wider pattern than the table has: kept, schemaless
                cls, services, periodic = None, (), False
            schema_id = 0
            if cls is not None:
                if cls.TYPE not in self._schemas:
                    self._schemas[cls.TYPE] = self._writer.register_schema(cls.TYPE, SCHEMA_ENCODING, schema_bytes(cls))
                schema_id = self._schemas[cls.TYPE]
            channel_id = self._writer.register_channel(key, MESSAGE_ENCODING, schema_id)
            self._channels[key] = (channel_id, cls, services, periodic)
            self.stats[key] = KeyStats(cls.TYPE if cls is not None else "")
        return self._channels[key]

    def _write(self, key: str, payload: bytes, log_time_ns: int) -> None:
        channel_id, cls, services, periodic = self._channel(key)
        st = self.stats[key]
        gates = services or (None,)
        if not all(g in self._open for g in gates):
            if any(g in self._closed for g in gates):
                st.late += 1
            else:
                st.early += 1
            return
        try:
            stamp_ns = keys.decode(key, payload).stamp_ns
        except DecodeError:
            stamp_ns = None
            st.undecodable += 1
        self._writer.add_message(channel_id, log_time=log_time_ns, data=payload,
                                 publish_time=0 if stamp_ns is None else stamp_ns, sequence=st.recorded)
        st.recorded += 1
        st.bytes += len(payload)
        if stamp_ns is not None:
            st.first_stamp_ns = stamp_ns if st.first_stamp_ns is None else min(st.first_stamp_ns, stamp_ns)
            st.last_stamp_ns = stamp_ns if st.last_stamp_ns is None else max(st.last_stamp_ns, stamp_ns)
            if self._duration_ns is not None and (periodic or not self._periodic_subscribed):
                self._first_ns = stamp_ns if self._first_ns is None else self._first_ns
                if stamp_ns - self._first_ns >= self._duration_ns:
                    self.window_over.set()

    # ---- the end ---------------------------------------------------------------------------------------
    def checks(self) -> list[KeyCheck]:
        """Per key (every concrete key recorded, and every one a publisher counted), recorded against
        published over the recorded interval. Call after `close`."""
        published: dict[str, int | None] = {}
        for service in sorted({s for _, s in self.marks if s is not None}):
            start = self.marks.get(("start", service), _UNMARKED)
            end = self.marks.get(("end", service), _UNMARKED)
            known = start is not _UNMARKED and isinstance(end, dict)
            for key in self._counted_keys(service, start, end):
                if not known or (key in published and published[key] is None):
                    published[key] = None
                    continue
                name = _counter(key)
                published[key] = (published.get(key) or 0) + end.get(name, 0) - (start or {}).get(name, 0)
        out = []
        for key in sorted(set(self.stats) | set(published)):
            st = self.stats.get(key) or KeyStats(keys.topic_for(key).message.TYPE)
            out.append(KeyCheck(key, st.message, st.recorded, st.undecodable, published.get(key)))
        return out

    def _counted_keys(self, service: str, *counters: Any) -> list[str]:
        """The concrete keys that `service` publishes among those recorded or subscribed: a key it
        counted of which nothing arrived is checked too."""
        found = [k for k, st in self.stats.items() if st.message and service in publisher_services(k)]
        for pattern in self.key_exprs:
            if not _is_key(pattern) or service not in publisher_services(pattern):
                continue
            if "*" not in pattern:
                found.append(pattern)
                continue
            parts = [re.escape(part.replace("/", "_")) for part in pattern.split("*")]
            regex = re.compile("([A-Za-z0-9_-]+)".join(parts) + "_out")
            for c in counters:
                for name in c if isinstance(c, dict) else ():
                    m = regex.fullmatch(name)
                    if m:
                        found.append(pattern.replace("*", m.group(1)))
        return list(dict.fromkeys(found))

    def close(self) -> list[KeyCheck]:
        """Drain the queue, write the counts and the summary, close the file; returns `checks()`."""
        if self._done:
            return self.checks()
        self._done = True
        self.detach()
        self._queue.put(_STOP)
        self._thread.join()
        checks = self.checks()
        try:
            self._writer.add_metadata(COUNTS_METADATA, {c.key: json.dumps(
                {"recorded": c.recorded, "undecodable": c.undecodable, "published": c.published}) for c in checks})
            self._writer.finish()
        finally:
            self._file.close()
        if self.error is not None:
            raise OSError(f"recording {self.path}: the writer failed: {self.error}") from self.error
        return checks


_UNMARKED = object()


def _counter(key: str) -> str:
    return counter_name(key, "out")


def check_lines(checks: Sequence[KeyCheck]) -> list[str]:
    """One line per key (recorded, published, what is missing), then a verdict; for tt up and tt record."""
    width = max((len(c.key) for c in checks), default=10)
    lines = []
    for c in checks:
        if c.published is not None:
            published = f"{c.published} published"
        else:
            published = "no publisher answered" if c.recorded == 0 else "publisher's count unknown"
        bad = f", {c.undecodable} undecodable" if c.undecodable else ""
        miss = ""
        if c.missing is not None and c.missing > 0:
            miss = f"  MISSING {c.missing}"
        elif c.missing is not None and c.missing < 0:
            miss = f"  ({-c.missing} more than counted: a message in flight at a counters query)"
        lines.append(f"  {c.key:{width}s} {c.message:17s} {c.recorded:8d} recorded, {published}{bad}{miss}")
    missing = [c for c in checks if c.missing is not None and c.missing > 0]
    unknown = [c.key for c in checks if c.published is None and c.recorded]
    if missing:
        lines.append(f"  messages missing on {len(missing)} key(s): "
                     + ", ".join(f"{c.key} {c.missing} of {c.published}" for c in missing))
    else:
        lines.append("  no message missing: every checked key has all that its publishers sent while recording"
                     + (f" (unchecked: {', '.join(unknown)})" if unknown else ""))
    return lines


# ---- reading --------------------------------------------------------------------------------------------
def iter_recording(path: Path, topics: Iterable[str] | None = None,
                   truncated: list[str] | None = None) -> Iterator[tuple[Schema | None, Channel, McapMessage]]:
    """The messages of a recording in file order (the order they were received). A file that a killed
    recorder left without its summary is read up to its last whole record; `truncated` gets the reason."""
    wanted = None if topics is None else set(topics)
    with Path(path).open("rb") as f:
        reader = make_reader(f)
        try:
            summary = reader.get_summary()
        except McapError as exc:
            if truncated is None:
                raise
            summary = None
            truncated.append(f"no summary ({exc})")
        if summary is not None:
            yield from reader.iter_messages(topics=wanted, log_time_order=False)
            return
        f.seek(0)
        try:
            for schema, channel, message in NonSeekingReader(f).iter_messages(log_time_order=False):
                if wanted is None or channel.topic in wanted:
                    yield schema, channel, message
        except (McapError, EOFError, ValueError, struct.error) as exc:
            truncated.append(f"read up to a broken record ({exc})")


def read_metadata(path: Path) -> dict[str, dict[str, str]]:
    """The metadata records of a recording, by name."""
    with Path(path).open("rb") as f:
        return {m.name: dict(m.metadata) for m in make_reader(f).iter_metadata()}


@dataclass(frozen=True)
class RecordingConfig:
    """How long `tt up` records and how its video looks."""

    duration_s: float = 20.0  #: record the first this many seconds of sim time [s]
    fps: int = 30  #: video frames per second of sim time
    width_px: int = 640
    height_px: int = 480
    camera: str = "spectator"  #: a camera of the scene
    overlay: bool = True  #: draw the sim time and the latest outcome into the video

    def __post_init__(self) -> None:
        if not (math.isfinite(self.duration_s) and self.duration_s > 0):
            raise ValueError(f"recording duration must be a positive number of seconds, got {self.duration_s}")
        if not 1 <= self.fps <= 240:
            raise ValueError("video fps must be between 1 and 240")
        if not (16 <= self.width_px <= 1280 and 16 <= self.height_px <= 720):
            raise ValueError("video size must be between 16x16 and 1280x720 px (the scene's offscreen buffer)")


@dataclass
class Recording:
    """What the video needs from a recording, each stream sorted by sim time."""

    t_arm_ns: np.ndarray  #: (N,) sim time [ns]
    q_rad: np.ndarray  #: (N, 7) joint angles [rad]
    t_ball_ns: np.ndarray  #: (M,) sim time [ns]
    p_WB_m: np.ndarray  #: (M, 3) ball centre [m], W
    in_play: np.ndarray  #: (M,) served and not yet decided
    outcomes: list[Outcome] = field(default_factory=list)  #: sorted by stamp_ns
    undecodable: int = 0  #: messages on these keys that did not decode (skipped)
    truncated: str = ""  #: why reading stopped early (a recorder that was killed), if it did


VIDEO_KEYS = (keys.SIM_WAM_STATE, keys.SIM_BALL_TRUTH, keys.SIM_OUTCOME)


def load_recording(path: Path, fps: int | None = None) -> Recording:
    """The arm states, ball truths and outcomes of a recording. `fps`: keep only the first arm and ball
    state of every 1/fps of sim time (a 500 Hz stream for a 30 fps video: one in 16), which is all the
    video shows; outcomes are kept whole."""
    period_ns = 0 if fps is None else 1_000_000_000 // fps
    arm: list[tuple[int, np.ndarray]] = []
    ball: list[tuple[int, np.ndarray, bool]] = []
    rec = Recording(np.zeros(0, np.int64), np.zeros((0, 7)), np.zeros(0, np.int64), np.zeros((0, 3)),
                    np.zeros(0, bool))
    bucket = {keys.SIM_WAM_STATE: -1, keys.SIM_BALL_TRUTH: -1}
    truncated: list[str] = []
    for _, channel, m in iter_recording(path, VIDEO_KEYS, truncated):
        topic = channel.topic
        if period_ns and topic in bucket:  # publish_time is the stamp: thin without decoding
            b = m.publish_time // period_ns
            if b == bucket[topic]:
                continue
            bucket[topic] = b
        try:
            msg = keys.decode(topic, m.data)
        except DecodeError:
            rec.undecodable += 1
            continue
        if isinstance(msg, ArmState):
            arm.append((msg.stamp_ns, msg.q))
        elif isinstance(msg, BallTruth):
            ball.append((msg.stamp_ns, msg.p_WB, msg.in_play))
        elif isinstance(msg, Outcome):
            rec.outcomes.append(msg)
    rec.truncated = "; ".join(truncated)
    arm.sort(key=lambda a: a[0])
    ball.sort(key=lambda b: b[0])
    if arm:
        rec.t_arm_ns = np.array([a[0] for a in arm], np.int64)
        rec.q_rad = np.array([a[1] for a in arm], float).reshape(-1, 7)
    if ball:
        rec.t_ball_ns = np.array([b[0] for b in ball], np.int64)
        rec.p_WB_m = np.array([b[1] for b in ball], float).reshape(-1, 3)
        rec.in_play = np.array([b[2] for b in ball], bool)
    rec.outcomes.sort(key=lambda o: o.stamp_ns)
    return rec


# ---- the video ------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class VideoResult:
    path: Path
    frames: int
    wall_s: float  #: how long rendering took


def _latest_at(t_ns: np.ndarray, t_frames_ns: np.ndarray) -> np.ndarray:
    """Index of the latest sample at or before each frame time (the first one before it starts): a held
    sample never blends the ball's jump from where the referee collected it into a streak."""
    return np.clip(np.searchsorted(t_ns, t_frames_ns, side="right") - 1, 0, None)


def _ball_px(p_WB: np.ndarray, cam_pos_W: np.ndarray, R_WC: np.ndarray, f_px: float,
             size_px: tuple[int, int]) -> tuple[int, int] | None:
    """Pixel of the ball's centre in a MuJoCo camera (axes x right, y up, z backwards), None if behind it."""
    p_C = R_WC.T @ (p_WB - cam_pos_W)
    if p_C[2] > -0.05:
        return None
    w, h = size_px
    return round(0.5 * w + f_px * p_C[0] / -p_C[2]), round(0.5 * h - f_px * p_C[1] / -p_C[2])


def _overlay(rgb: np.ndarray, t_ns: int, outcomes: list[Outcome], ball_px: tuple[int, int] | None) -> None:
    """Sim time, the latest verdict, and a ring round the ball (40 mm: a few pixels from the spectator)."""
    import cv2

    if ball_px is not None:
        cv2.circle(rgb, ball_px, 9, (255, 200, 0), 1, cv2.LINE_AA)
    cv2.putText(rgb, f"sim t = {t_ns / 1e9:6.2f} s", (10, 24), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (255, 255, 255), 1,
                cv2.LINE_AA)
    shown = [o for o in outcomes if 0 <= t_ns - o.stamp_ns < 2_000_000_000]  # each verdict shows for 2 s
    if shown:
        o = shown[-1]
        cv2.putText(rgb, f"ball {o.ball_id}: {o.outcome}", (10, 48), cv2.FONT_HERSHEY_SIMPLEX, 0.6,
                    (255, 230, 120), 1, cv2.LINE_AA)


def render_video(recording: Recording, video_path: Path, world: WorldConfig, config: RecordingConfig) -> VideoResult:
    """Pose the scene of `world` from `recording` and write an mp4 from `config.camera`.

    One frame per 1/fps of sim time from the first arm state to the last sample; each frame shows the
    latest arm state and ball position at or before its time. Raises ValueError for a recording without
    arm states.
    """
    import mujoco

    from sim_bridge.video import VideoWriter
    from sim_bridge.world import ARM_JOINTS, P_BALL_PARKED_W, CameraConfig, CameraRenderer, FrameSnapshot, load_scene

    if len(recording.t_arm_ns) == 0:
        raise ValueError("the recording holds no arm state: nothing to render")
    started = time.monotonic()
    model = load_scene(world)
    if mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, config.camera) < 0:
        raise ValueError(f"scene {world.scene_path} has no camera named {config.camera!r}")
    arm_qpos = np.array([model.joint(j).qposadr[0] for j in ARM_JOINTS])
    ball_qpos = int(model.joint("ball_free").qposadr[0])
    t0_ns = int(recording.t_arm_ns[0])
    t_end_ns = int(max(recording.t_arm_ns[-1], recording.t_ball_ns[-1] if len(recording.t_ball_ns) else 0))
    n_frames = (t_end_ns - t0_ns) * config.fps // 1_000_000_000 + 1
    t_frames_ns = t0_ns + np.arange(n_frames, dtype=np.int64) * 1_000_000_000 // config.fps
    arm_i = _latest_at(recording.t_arm_ns, t_frames_ns)
    have_ball = len(recording.t_ball_ns) > 0
    ball_i = _latest_at(recording.t_ball_ns, t_frames_ns)  # used only where have_ball
    renderer = CameraRenderer(model, CameraConfig(names=(config.camera,), width=config.width_px,
                                                  height=config.height_px, fps=config.fps))
    cam = model.camera(config.camera)
    f_px = 0.5 * config.height_px / np.tan(0.5 * np.deg2rad(cam.fovy[0]))
    qpos = model.qpos0.copy()
    qpos[ball_qpos + 3:ball_qpos + 7] = (1.0, 0.0, 0.0, 0.0)
    try:
        with VideoWriter(video_path, config.fps, config.width_px, config.height_px) as writer:
            for k, t_ns in enumerate(t_frames_ns.tolist()):
                qpos[arm_qpos] = recording.q_rad[arm_i[k]]
                before_ball = not have_ball or t_ns < recording.t_ball_ns[0]
                p_WB = np.array(P_BALL_PARKED_W) if before_ball else recording.p_WB_m[ball_i[k]]
                qpos[ball_qpos:ball_qpos + 3] = p_WB
                rgb = renderer.render(FrameSnapshot(k, t_ns, qpos, p_WB))[0].image().copy()
                if config.overlay:
                    in_play = not before_ball and bool(recording.in_play[ball_i[k]])
                    d = renderer.data  # the camera's pose as the renderer just computed it
                    ball_px = _ball_px(p_WB, d.cam_xpos[cam.id], d.cam_xmat[cam.id].reshape(3, 3), f_px,
                                       (config.width_px, config.height_px)) if in_play else None
                    _overlay(rgb, t_ns, recording.outcomes, ball_px)
                writer.write(rgb)
    finally:
        renderer.close()
    return VideoResult(Path(video_path), writer.frames, time.monotonic() - started)
