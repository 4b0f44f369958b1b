"""Who may do what on a run's Zenoh network: the identities of a run and the router's access rules.

Zenoh's own access control does the enforcing (``access_control`` in the
router's configuration, with ``default_permission = "deny"``), after its
user/password authentication (``transport/auth/usrpwd``) has told the router
which identity is on each link. This module only says what each identity may
do, in Zenoh's rule format, from the keys of :mod:`protocol.keys`:

==============  ==============================================================
identity        may
==============  ==============================================================
robots process  put where its robots are the sender (``nbr/*/<i>/*``, its
                commands, status, estimates and wait reports); declare only
                its robots' tokens; query only their sensor keys; subscribe
                only to their inboxes, the clock, and the tokens of robots
                and of the world
world           publish the clock, the truth and its wait reports; answer
                sensor and map queries; hold the world's token; read the
                commands, the supervisor's ``faults`` and every token
supervisor      read everything of the run; publish ``faults``; declare the
                supervisor's token and ``exited`` tokens
monitor         read everything of the run, query the map; nothing else
router          a peered router: everything of the run, both ways (each
                router enforces the rules on its own clients)
==============  ==============================================================

A rule acts on the router that holds it and on the links of its clients;
a router's own session (the world, in a local run) is not filtered, and a
process's own subscriptions see its own puts without the router. Anything
no rule allows is dropped by the router without a word to the sender.

Every rule is per run: the key expressions start with ``scout/<run>/``.
"""

from __future__ import annotations

from dataclasses import dataclass

from protocol import keys
from protocol.errors import ConfigError

#: Roles of identities (the first part of a username).
IDENTITY_ROLES = ("world", "supervisor", "robots", "monitor", "router")

#: Zenoh 1.10's names of the messages an access rule can match.
PUBLISH = ("put", "delete")
READ = ("declare_subscriber", "declare_liveliness_subscriber", "liveliness_query")
ALL_MESSAGES = ("put", "delete", "declare_subscriber", "query", "declare_queryable", "reply", "liveliness_token",
                "declare_liveliness_subscriber", "liveliness_query")


@dataclass(frozen=True)
class Identity:
    """One process's identity on the network: its Zenoh username and what it is.

    ``role`` is one of :data:`IDENTITY_ROLES`; ``robots`` are the robot ids a
    ``robots`` process holds. The username is ``role`` (``world``,
    ``supervisor``, ``monitor``), ``robots-<first id>`` or ``router-<n>``.
    """

    role: str
    robots: tuple[int, ...] = ()
    number: int = 0

    def __post_init__(self) -> None:
        if self.role not in IDENTITY_ROLES:
            raise ConfigError(f"must be one of {IDENTITY_ROLES}, got {self.role!r}", "identity.role")
        if (self.role == "robots") != bool(self.robots):
            raise ConfigError("a robots identity needs its robot ids, and only it has any", "identity.robots")
        for i in self.robots:
            keys.alive_key("x", "robot", i)  # a valid robot id, or ProtocolError

    @property
    def user(self) -> str:
        if self.role == "robots":
            return f"robots-{min(self.robots)}"
        if self.role == "router":
            return f"router-{self.number}"
        return self.role


def robot_groups(robots: int, agents_per_process: int) -> list[tuple[int, ...]]:
    """The robot ids of each process of a run, in order (as ``scout run`` starts them)."""
    if not (isinstance(robots, int) and robots >= 1 and isinstance(agents_per_process, int)
            and agents_per_process >= 1):
        raise ConfigError(f"need at least one robot and one robot a process, got {robots!r} and "
                          f"{agents_per_process!r}", "robots")
    ids = list(range(robots))
    return [tuple(ids[k:k + agents_per_process]) for k in range(0, robots, agents_per_process)]


def run_identities(robots: int, agents_per_process: int, routers: int = 0,
                   extra_groups: tuple[tuple[int, ...], ...] = ()) -> list[Identity]:
    """Every identity of a run: world, supervisor, monitor, one per robot process, ``routers`` peered routers.

    ``extra_groups``: robot processes beyond the run's own (an identity
    with robot ids the run does not have may speak only as those ids).
    """
    out = [Identity("world"), Identity("supervisor"), Identity("monitor")]
    out += [Identity("robots", g) for g in (*robot_groups(robots, agents_per_process), *extra_groups)]
    out += [Identity("router", number=n) for n in range(routers)]
    held = [r for i in out for r in i.robots]
    if len(set(held)) != len(held):
        raise ConfigError("a robot id is in two robot processes", "identities")
    return out


def _rule(rule_id: str, flow: str, messages: tuple[str, ...], key_exprs: list[str]) -> dict:
    return {"id": rule_id, "permission": "allow", "flows": [flow], "messages": list(messages),
            "key_exprs": sorted(set(key_exprs))}


def _grants(run: str, ident: Identity) -> list[tuple[str, tuple[str, ...], list[str]]]:
    """What ``ident`` may do, as ``(flow, messages, key expressions)``; ingress is from it, egress to it."""
    p, everything = keys.run_prefix(run), keys.run_all(run)
    # Who subscribes to or answers what is routing, not data: a publisher or a querier that is not told
    # of a matching subscription or queryable sends nothing. (A rule matches a declaration only when it
    # includes the declared key expression, so these cannot be narrowed to the keys it may use.)
    routing = ("egress", ("declare_subscriber", "declare_queryable"), [everything])
    alive_robots, alive_world = keys.alive_all(run, "robot"), keys.alive_key(run, "world", 0)
    if ident.role == "robots":
        ids = ident.robots
        sent = [f"{p}/nbr/*/{i}/*" for i in ids]
        sent += [k for i in ids for k in (keys.cmd_key(run, i), keys.status_key(run, i), keys.est_key(run, i),
                                          keys.wait_key(run, "robot", i))]
        inbox = [keys.nbr_inbox(run, i) for i in ids] + [keys.clock_key(run)]
        sensors = [keys.sensor_key(run, i) for i in ids]
        tokens = [keys.alive_key(run, "robot", i) for i in ids]
        return [
            routing,
            ("ingress", PUBLISH, sent),
            ("ingress", ("declare_subscriber",), inbox),
            ("ingress", ("declare_liveliness_subscriber", "liveliness_query"), [alive_robots, alive_world]),
            ("ingress", ("query",), sensors),
            ("ingress", ("liveliness_token",), tokens),
            ("egress", ("put",), inbox),
            ("egress", ("reply",), sensors),
            ("egress", ("liveliness_token",), [alive_robots, alive_world]),
        ]
    if ident.role == "world":
        published = [keys.clock_key(run), keys.truth_key(run), keys.wait_key(run, "world", 0)]
        answered = [keys.sensor_all(run), keys.map_key(run)]
        read = [keys.cmd_all(run), keys.faults_key(run)]
        return [
            routing,
            ("ingress", PUBLISH, published),
            ("ingress", ("declare_queryable", "reply"), answered),
            ("ingress", ("liveliness_token",), [alive_world]),
            ("ingress", ("declare_subscriber",), read),
            ("ingress", ("declare_liveliness_subscriber", "liveliness_query"), [keys.alive_all(run)]),
            ("egress", ("put",), read),
            ("egress", ("query",), answered),
            ("egress", ("liveliness_token",), [keys.alive_all(run)]),
        ]
    if ident.role in ("supervisor", "monitor"):
        grants = [
            routing,
            ("ingress", READ, [everything]),
            ("ingress", ("query",), [keys.map_key(run)]),
            ("egress", ("put", "liveliness_token", "reply"), [everything]),
        ]
        if ident.role == "supervisor":
            grants += [
                ("ingress", PUBLISH, [keys.faults_key(run)]),
                ("ingress", ("liveliness_token",), [keys.alive_key(run, "supervisor", 0), keys.alive_all(run, "exited")]),
            ]
        return grants
    return [("ingress", ALL_MESSAGES, [everything]), ("egress", ALL_MESSAGES, [everything])]  # router


def access_control(run: str, identities: list[Identity], router_zids: dict[str, str] | None = None) -> dict:
    """The router's ``access_control`` section for a run: default deny, one policy per identity.

    A subject is a username, which Zenoh's usrpwd authentication proves on
    the router that accepts a link. On a link a router dials, the other end
    proves nothing to it (usrpwd authenticates the dialer only), so the
    router it dials is a subject by its Zenoh id (``router_zids``: username
    -> id, fixed by its credentials). A Zenoh id is no proof: any client may
    claim one, and Zenoh refuses a second link with an id only while the
    first is up. So only the router that dials holds such a subject, for the
    one router it dials (the hub, ``router-0``), and dials it as it starts.
    """
    router_zids = router_zids or {}
    rules, subjects, policies = [], [], []
    for ident in identities:
        subject = f"s-{ident.user}"
        subjects.append({"id": subject, "usernames": [ident.user]})
        names = [subject]
        if ident.user in router_zids:
            names.append(f"{subject}-zid")
            subjects.append({"id": names[-1], "zids": [router_zids[ident.user]]})
        ids = []
        for n, (flow, messages, exprs) in enumerate(_grants(run, ident)):
            ids.append(f"{ident.user}-{n}")
            rules.append(_rule(ids[-1], flow, messages, exprs))
        policies.append({"rules": ids, "subjects": names})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": policies}


__all__ = ["ALL_MESSAGES", "IDENTITY_ROLES", "Identity", "access_control", "robot_groups", "run_identities"]
