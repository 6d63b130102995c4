"""The stack's process graph, declared once: which services exist, how each is started, what each
publishes and subscribes, who takes part in lockstep, and which deployment profile runs which services.

Everything that needs the graph reads it from here: `tt up` and `tt bench` (what to start), `tt topics` and
docs/interfaces.md (who publishes and who listens to each key), sim_bridge's lockstep participants, and
the tests that hold the nodes, compose.yaml and the configs to it (tests/unit/test_graph*.py). A test
starts every node against a recording session and checks that what it declares on the bus is exactly
what is declared here.

A link may exist only in some profiles (`sim`: the simulated world and arm; `lab`: the real arm and
cameras, no sim_bridge) or run modes (`realtime`, `lockstep`): the driver talks to the simulated arm over
the bus only in `sim`, and the planner listens to sim_bridge's status only in lockstep.
"""

from __future__ import annotations

from dataclasses import dataclass

from interfaces import keys

PROFILES = ("sim", "lab")
RUN_MODES = ("realtime", "lockstep")
#: Every service also declares these: its liveliness token and its counters queryable.
PER_SERVICE_KEYS = (keys.ALIVE, keys.ADMIN_COUNTERS)


@dataclass(frozen=True)
class Link:
    """One key a participant publishes or subscribes to, and where that link exists."""

    key: str  #: a key of interfaces.keys.TOPICS ('*' chunks: one per camera)
    profiles: tuple[str, ...] = PROFILES
    run_modes: tuple[str, ...] = RUN_MODES

    def __post_init__(self) -> None:
        keys.topic_for(self.key)  # KeyError for a key that is not in the table
        if not set(self.profiles) <= set(PROFILES) or not set(self.run_modes) <= set(RUN_MODES):
            raise ValueError(f"link {self.key}: profiles {self.profiles} / run modes {self.run_modes} unknown")

    def active(self, profile: str, run_mode: str) -> bool:
        return profile in self.profiles and run_mode in self.run_modes

    def note(self) -> str:
        """'' when the link always exists, else where it does, e.g. 'sim, realtime'."""
        where = [p for p in self.profiles if self.profiles != PROFILES]
        where += [m for m in self.run_modes if self.run_modes != RUN_MODES]
        return ", ".join(where)


@dataclass(frozen=True)
class Participant:
    """A process on the bus: a service that `tt up` starts, or the operator's tools."""

    name: str
    module: str  #: `python -m <module>` runs it
    description: str
    publishes: tuple[Link, ...]
    subscribes: tuple[Link, ...]
    profiles: tuple[str, ...] = PROFILES  #: the deployment profiles that run it
    #: Lockstep: sim_bridge waits for this process's answers before it steps (docs/architecture.md).
    lockstep_participant: bool = False

    def publications(self, profile: str, run_mode: str) -> tuple[str, ...]:
        return tuple(link.key for link in self.publishes if link.active(profile, run_mode))

    def subscriptions(self, profile: str, run_mode: str) -> tuple[str, ...]:
        return tuple(link.key for link in self.subscribes if link.active(profile, run_mode))


def _links(*entries: str | Link) -> tuple[Link, ...]:
    return tuple(e if isinstance(e, Link) else Link(e) for e in entries)


SIM_BRIDGE = Participant(
    "sim_bridge", "sim_bridge", "the MuJoCo world: arm, ball, launcher, referee, rendered cameras",
    publishes=_links(keys.CLOCK, keys.SIM_CAMERA_FRAME, keys.SIM_CAMERA_CALIBRATION, keys.SIM_BALL_TRUTH,
                     keys.SIM_BALL_TRUTH_BATCH, keys.SIM_OUTCOME, keys.SIM_WAM_STATE, keys.SIM_STATUS,
                     Link(keys.SIM_LOCKSTEP_TICK, run_modes=("lockstep",))),
    subscribes=_links(keys.SIM_WAM_TORQUE, keys.PLANNER_STATUS, keys.SIM_SERVE),
    profiles=("sim",))
WAM_DRIVER = Participant(
    "wam_driver", "services.wam_driver", "500 Hz control of the arm: trajectories in, torques out, safety",
    publishes=_links(keys.WAM_STATE, keys.WAM_STATUS, Link(keys.SIM_WAM_TORQUE, profiles=("sim",))),
    subscribes=_links(keys.PLANNER_TRAJECTORY, Link(keys.SIM_WAM_STATE, profiles=("sim",)),
                      Link(keys.SIM_LOCKSTEP_TICK, profiles=("sim",), run_modes=("lockstep",))),
    lockstep_participant=True)
VISION = Participant(
    "vision", "services.vision", "camera frames -> ball detection -> triangulated 3-D ball, per frame set",
    publishes=_links(keys.VISION_BALL),
    subscribes=_links(Link(keys.SIM_CAMERA_FRAME, profiles=("sim",)),
                      Link(keys.SIM_CAMERA_CALIBRATION, profiles=("sim",))))
PLANNER = Participant(
    "planner", "services.planner", "the paper's model: estimator, stages, hitting point, goal, IK, quintics",
    publishes=_links(keys.PLANNER_TRAJECTORY, keys.PLANNER_STATUS),
    subscribes=_links(keys.VISION_BALL, keys.WAM_STATE,
                      Link(keys.SIM_STATUS, profiles=("sim",), run_modes=("lockstep",))),
    lockstep_participant=True)

#: The services in start order (`tt up` starts them in this order, after the router).
SERVICES: tuple[Participant, ...] = (SIM_BRIDGE, WAM_DRIVER, VISION, PLANNER)
#: The operator's side: `tt up`, `tt bench`, recordings, tests and user scripts. It listens to what it
#: reports and may ask sim_bridge for a serve; it never commands the arm.
OPERATOR = Participant(
    "tt", "tt.cli", "the operator's tools: tt up, tt bench, recordings, scripts",
    publishes=_links(Link(keys.SIM_SERVE, profiles=("sim",))),
    subscribes=_links(*(Link(k, profiles=("sim",)) for k in (keys.SIM_OUTCOME, keys.SIM_BALL_TRUTH,
                                                              keys.SIM_BALL_TRUTH_BATCH, keys.SIM_WAM_STATE,
                                                              keys.SIM_WAM_TORQUE, keys.SIM_CAMERA_FRAME,
                                                              keys.SIM_STATUS)),
                      keys.VISION_BALL, keys.PLANNER_STATUS, keys.WAM_STATE))
#: Subscriptions that nobody publishes in a profile, and what that means (tests/unit/test_graph_nodes.py holds
#: every other subscription to a publisher).
KNOWN_GAPS: dict[tuple[str, str], str] = {}
#: The bus's router: started before the services; it carries no messages of its own.
ROUTER = "router"
LOCKSTEP_PARTICIPANTS: tuple[str, ...] = tuple(s.name for s in SERVICES if s.lockstep_participant)


def service(name: str) -> Participant:
    """The service called `name`; ValueError naming the known ones otherwise."""
    for s in SERVICES:
        if s.name == name:
            return s
    raise ValueError(f"{name!r} is not a service of the stack (known: {[s.name for s in SERVICES]})")


def services_in(profile: str) -> tuple[Participant, ...]:
    """The services a deployment profile runs, in start order."""
    if profile not in PROFILES:
        raise ValueError(f"profile {profile!r} is not one of {PROFILES}")
    return tuple(s for s in SERVICES if profile in s.profiles)


def publishers_of(key: str) -> tuple[tuple[Participant, Link], ...]:
    """Who publishes table key `key`, with the link (its profiles and run modes)."""
    return tuple((p, link) for p in (*SERVICES, OPERATOR) for link in p.publishes if link.key == key)


def subscribers_of(key: str) -> tuple[tuple[Participant, Link], ...]:
    """Who subscribes to table key `key`, with the link."""
    return tuple((p, link) for p in (*SERVICES, OPERATOR) for link in p.subscribes if link.key == key)


def names(links: tuple[tuple[Participant, Link], ...]) -> list[str]:
    """'wam_driver (sim, lockstep)'-style names of the participants of links, for tables."""
    return [p.name + (f" ({link.note()})" if link.note() else "") for p, link in links]


def publisher_names(key: str) -> list[str]:
    """Who publishes `key`, for `tt topics` and docs/interfaces.md (every service answers the per-service keys)."""
    return ["every service"] if key in PER_SERVICE_KEYS else names(publishers_of(key))


def subscriber_names(key: str) -> list[str]:
    """Who subscribes to `key` (the per-service keys are queried by the operator's tools)."""
    return [OPERATOR.name] if key in PER_SERVICE_KEYS else names(subscribers_of(key))
