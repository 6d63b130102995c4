"""`tt replay FILE`: play a recording (tt/recording.py) back onto the bus: the recorded payload bytes,
unchanged, on the recorded keys, in the order they were received.

    tt replay run.mcap                                  # everything, with the recorded timing
    tt replay run.mcap --speed realtime --rate 2        # twice as fast
    tt replay run.mcap --keys tt/vision/ball tt/wam/state --speed lockstep -e tcp/127.0.0.1:7447

Speeds:

- `realtime`: the recorded timing, the gaps between receive times (`log_time`) divided by `--rate`.
  Congestion control DROP, as the stack's own realtime publishers.
- `asap`: in recorded order as fast as the bus takes them (congestion control BLOCK).
- `lockstep`: as `asap`, and paced by the receivers' lockstep answers (docs/interfaces.md, "Lockstep: who
  answers what"): the next message on a key goes out only once the previous one is answered, e.g. the
  next BallObservation only once the PlannerStatus with obs_seq = the last one's seq is on the bus.
  Without that a planner, which takes its time per observation, would be handed the driver's states far
  ahead of its observations; it keeps the last 4 s of them, and would lose the ones it plans from. A key
  is paced only when its answering service is on the bus and the answer's key is not itself replayed.

Before the first message it waits (up to `--wait-s`) until every replayed key has a subscriber, since a
message put before anyone listens is lost, and, in lockstep, for the answering services.
"""

from __future__ import annotations

import argparse
import contextlib
import fnmatch
import signal
import sys
import threading
import time
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from interfaces import graph, keys
from interfaces.codec import DecodeError, Message
from runtime.bus_config import add_bus_arguments, bus_from_arguments
from runtime.deployment import DEFAULT_CONFIG, ConfigError, bus_config, load_deployment
from tt.record import join
from tt.recording import iter_recording, publisher_services

SPEEDS = ("realtime", "asap", "lockstep")
#: After the last message, the session stays open this long [s] so that what is queued goes out.
LINGER_S = 0.5


@dataclass(frozen=True)
class Answer:
    """How the lockstep protocol answers a message: on `key`, from `service`, naming it by
    `answer_field` = the message's `seq_field`."""

    key: str
    service: str
    seq_field: str
    answer_field: str


#: Table key -> its lockstep answer (docs/interfaces.md, "Lockstep: who answers what").
ANSWERS: dict[str, Answer] = {
    keys.SIM_WAM_STATE: Answer(keys.SIM_WAM_TORQUE, "wam_driver", "seq", "seq"),
    keys.SIM_CAMERA_FRAME: Answer(keys.VISION_BALL, "vision", "seq", "seq"),
    keys.VISION_BALL: Answer(keys.PLANNER_STATUS, "planner", "seq", "obs_seq"),
}


class ReplayError(RuntimeError):
    """The replay cannot go on (no answer in time)."""


def select_topics(recorded: Sequence[str], patterns: Sequence[str] | None) -> list[str]:
    """The recorded topics (concrete keys) that the glob-like `patterns` select, in recorded order; all of
    them without patterns. ValueError for a pattern that selects nothing."""
    if not patterns:
        return list(recorded)
    chosen: set[str] = set()
    for pattern in patterns:
        found = [t for t in recorded if fnmatch.fnmatchcase(t, pattern)]
        if not found:
            raise ValueError(f"--keys {pattern!r} selects none of the recorded keys: {', '.join(recorded)}")
        chosen.update(found)
    return [t for t in recorded if t in chosen]


def recorded_topics(path: Path) -> list[str]:
    """The topics of a recording, in the order of their channels (from the summary, or a full read)."""
    from mcap.reader import make_reader

    with Path(path).open("rb") as f:
        try:
            summary = make_reader(f).get_summary()
        except Exception:  # no summary (a killed recorder): read the channels off the messages
            summary = None
    if summary is not None:
        return list(dict.fromkeys(c.topic for _, c in sorted(summary.channels.items())))
    return list(dict.fromkeys(c.topic for _, c, _ in iter_recording(path, None, [])))


def realtime_delay_s(log_time_ns: int, first_log_ns: int, started_ns: int, now_ns: int, rate: float) -> float:
    """How long to wait before a message received `log_time_ns - first_log_ns` after the first one, when
    the replay started at `started_ns` and plays `rate` times as fast [s] (<= 0: it is due)."""
    return (started_ns + (log_time_ns - first_log_ns) / rate - now_ns) / 1e9


class Answers:
    """The newest seq each answer key has named, fed from the bus."""

    def __init__(self) -> None:
        self.cond = threading.Condition()
        self.newest: dict[str, int] = {}

    def on_answer(self, answer: Answer, msg: Message) -> None:
        seq = getattr(msg, answer.answer_field)
        if seq is None:
            return
        with self.cond:
            self.newest[answer.key] = max(self.newest.get(answer.key, -1), seq)
            self.cond.notify_all()

    def wait(self, answer: Answer, seq: int, timeout_s: float, stopping: threading.Event) -> None:
        deadline = time.monotonic() + timeout_s
        with self.cond:
            while self.newest.get(answer.key, -1) < seq:
                remaining = deadline - time.monotonic()
                if stopping.is_set():
                    return
                if remaining <= 0:
                    raise ReplayError(f"no answer on {answer.key} from {answer.service} naming {answer.answer_field} "
                                      f"{seq} within {timeout_s:g} s")
                self.cond.wait(min(remaining, 0.1))


def _paced(topics: Sequence[str], session: Any, answers: Answers, deadline: float,
           stopping: threading.Event) -> dict[str, Answer]:
    """Replayed table key -> its answer, for the keys lockstep paces: the answer's key is not replayed and
    the answering service is on the bus (looked for until `deadline`: a session that has just joined
    learns of the others' liveliness tokens in its first moments). Subscribes to the answers first, so
    that the subscription reaches the answering service before the first message does."""
    replayed = {keys.topic_for(t).key for t in topics if _in_table(t)}
    candidates = {k: ANSWERS[k] for k in replayed if k in ANSWERS and ANSWERS[k].key not in replayed}
    for answer in {a.key: a for a in candidates.values()}.values():
        def on_sample(sample: Any, answer: Answer = answer) -> None:
            with contextlib.suppress(DecodeError):  # a malformed answer names nothing
                answers.on_answer(answer, keys.decode(str(sample.key_expr), sample.payload.to_bytes()))
        session.declare_subscriber(answer.key, on_sample)
    alive: set[str] = set()
    for service in sorted({a.service for a in candidates.values()}):
        while True:
            replies = session.liveliness().get(keys.alive_key(service), timeout=0.5)
            if any(r.ok is not None for r in replies):
                alive.add(service)
                break
            if stopping.is_set() or time.monotonic() >= deadline:
                break
            time.sleep(0.1)
    return {k: a for k, a in candidates.items() if a.service in alive}


def _in_table(topic: str) -> bool:
    try:
        keys.topic_for(topic)
    except KeyError:
        return False
    return True


def replay(path: Path, topics: Sequence[str], session: Any, speed: str, rate: float = 1.0, wait_s: float = 5.0,
           answer_timeout_s: float = 30.0, stopping: threading.Event | None = None,
           say: Callable[[str], object] = print, publishing: dict[str, Any] | None = None) -> Counter[str]:
    """Publish the messages of `topics` from `path` on `session` (or on `publishing[topic]`, the session of
    the topic's publisher on a secured bus); returns the count per topic."""
    import zenoh

    stopping = stopping or threading.Event()
    congestion = zenoh.CongestionControl.DROP if speed == "realtime" else zenoh.CongestionControl.BLOCK
    publishing = publishing or {}
    pubs = {t: publishing.get(t, session).declare_publisher(t, congestion_control=congestion) for t in topics}
    answers = Answers()
    deadline = time.monotonic() + wait_s
    while not stopping.is_set() and time.monotonic() < deadline:
        if all(p.matching_status.matching for p in pubs.values()):
            break
        time.sleep(0.05)
    paced = _paced(topics, session, answers, deadline, stopping) if speed == "lockstep" else {}
    silent = [t for t, p in pubs.items() if not p.matching_status.matching]
    if silent:
        say(f"tt replay: no subscriber after {wait_s:g} s on {', '.join(silent)}: replayed all the same")
    if paced:
        say("tt replay: lockstep, paced by " + ", ".join(f"{a.key} ({a.service}) for {k}" for k, a in paced.items()))
    outstanding: dict[str, tuple[Answer, int]] = {}  # topic -> the answer its last message awaits
    sent: Counter[str] = Counter()
    first_log_ns: int | None = None
    started_ns = time.monotonic_ns()
    truncated: list[str] = []
    for _, channel, m in iter_recording(path, topics, truncated):
        if stopping.is_set():
            break
        topic = channel.topic
        if speed == "realtime":
            first_log_ns = m.log_time if first_log_ns is None else first_log_ns
            delay_s = realtime_delay_s(m.log_time, first_log_ns, started_ns, time.monotonic_ns(), rate)
            if delay_s > 0 and stopping.wait(delay_s):
                break
        if topic in outstanding:
            answer, seq = outstanding.pop(topic)
            answers.wait(answer, seq, answer_timeout_s, stopping)
        pubs[topic].put(m.data)
        sent[topic] += 1
        answer = paced.get(keys.topic_for(topic).key) if paced and _in_table(topic) else None
        if answer is not None:
            with contextlib.suppress(DecodeError):  # the receivers drop it: nothing answers it
                outstanding[topic] = (answer, getattr(keys.decode(topic, m.data), answer.seq_field))
    for answer, seq in outstanding.values():
        answers.wait(answer, seq, answer_timeout_s, stopping)
    if truncated:
        say(f"tt replay: {path} ends early ({'; '.join(truncated)}): replayed what came before")
    time.sleep(LINGER_S)
    return sent


def _positive(text: str) -> float:
    value = float(text)
    if not value > 0:
        raise argparse.ArgumentTypeError(f"must be positive, got {text!r}")
    return value


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="tt replay", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("recording", type=Path, help="an MCAP recording of the bus (tt record, tt up)")
    parser.add_argument("--config", type=Path, default=DEFAULT_CONFIG, help="deployment TOML (its [bus] table)")
    add_bus_arguments(parser)
    parser.add_argument("--keys", nargs="+", metavar="PATTERN",
                        help="glob-like patterns over the recorded keys (default: all of them)")
    parser.add_argument("--speed", choices=SPEEDS, default="realtime",
                        help="realtime: the recorded timing; asap: as fast as the bus takes them; lockstep: "
                             "paced by the receivers' lockstep answers (default realtime)")
    parser.add_argument("--rate", type=_positive, default=1.0, metavar="X",
                        help="realtime: play X times as fast as recorded (default 1)")
    parser.add_argument("--wait-s", type=float, default=5.0, metavar="S",
                        help="wait up to S seconds for a subscriber on every replayed key (default 5)")
    parser.add_argument("--answer-timeout-s", type=_positive, default=30.0, metavar="S",
                        help="lockstep: give up when an answer takes longer than S seconds of wall time")
    parser.add_argument("--as", dest="as_identity", metavar="IDENTITY",
                        help="publish every key as this identity of the credentials (default on a secured "
                             "bus: each key as the service that publishes it)")
    args = parser.parse_args(argv)
    if args.rate != 1.0 and args.speed != "realtime":
        parser.error("--rate goes with --speed realtime")
    if not args.recording.is_file():
        parser.error(f"no such recording: {args.recording}")
    try:
        doc = load_deployment(args.config)
        bus = bus_from_arguments(bus_config(doc), args)
    except ConfigError as exc:
        print(f"tt replay: {exc}", file=sys.stderr)
        return 2
    try:
        topics = select_topics(recorded_topics(args.recording), args.keys)
    except ValueError as exc:
        parser.error(str(exc))
    stopping = threading.Event()
    signal.signal(signal.SIGINT, lambda *_: stopping.set())
    signal.signal(signal.SIGTERM, lambda *_: stopping.set())
    # On a secured bus the access rules let only a key's publisher put on it: each key is replayed from a
    # session of its publisher's identity (or of --as), the answers are watched as the operator's tools.
    identities = {t: args.as_identity or graph.OPERATOR.name for t in topics}
    if bus.auth == "tls" and args.as_identity is None:
        for t in topics:
            publishers = publisher_services(t)
            if len(publishers) != 1:
                parser.error(f"{t} is published by {list(publishers) or 'nobody'}: name the identity to replay it as "
                             f"with --as")
            identities[t] = publishers[0]
    sessions: dict[str, Any] = {}
    try:
        for identity in (graph.OPERATOR.name, *sorted(set(identities.values()))):
            if identity not in sessions:
                sessions[identity] = join(bus, 20.0, identity)
    except ConnectionError as exc:
        print(f"tt replay: {exc}", file=sys.stderr)
        for s in sessions.values():
            s.close()
        return 1
    session = sessions[graph.OPERATOR.name]
    started = time.monotonic()
    try:
        sent = replay(args.recording, topics, session, args.speed, args.rate, args.wait_s, args.answer_timeout_s,
                      stopping, publishing={t: sessions[i] for t, i in identities.items()})
    except ReplayError as exc:
        print(f"tt replay: {exc}", file=sys.stderr)
        return 1
    finally:
        for s in sessions.values():
            s.close()
    wall_s = time.monotonic() - started
    print(f"tt replay: {sum(sent.values())} messages on {len(sent)} keys in {wall_s:.1f} s"
          + (" (stopped)" if stopping.is_set() else ""))
    width = max((len(t) for t in topics), default=10)
    for topic in topics:
        print(f"  {topic:{width}s} {sent[topic]:8d}")
    return 0
