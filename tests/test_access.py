"""The run's identities and access rules, enforced by a real Zenoh router (protocol/access.py, credentials)."""

from __future__ import annotations

import json
import os
import stat
import threading
import time

import pytest
import zenoh

from protocol import access, keys
from protocol.errors import ConfigError
from protocol.io.credentials import load_credentials, read_login, write_credentials
from protocol.io.transport import ZenohSettings, open_session, unix_endpoint

RUN = "acl"


class Net:
    """A router holding the rules of an 8-robot run (two robots a process), with the world's queryable in it."""

    def __init__(self, tmp_path) -> None:
        self.creds = write_credentials(tmp_path / "creds", RUN, access.run_identities(8, 2))
        self.endpoint = unix_endpoint("router", str(tmp_path))
        self.router = ZenohSettings(mode="router", listen=(self.endpoint,), users_file=str(self.creds.users_file),
                                    access_file=str(self.creds.access_file))

    def client(self, user: str | None = None, credentials_file: str | None = None, connect_timeout_s: float = 10.0):
        if user is not None:
            credentials_file = str(self.creds.file_of(user))
        return open_session(ZenohSettings(mode="client", connect=(self.endpoint,), credentials_file=credentials_file),
                            connect_timeout_s)


@pytest.fixture
def net(tmp_path):
    n = Net(tmp_path)
    with open_session(n.router) as world:
        world.declare_queryable(keys.sensor_all(RUN), lambda q: q.reply(q.key_expr, b"reading"))
        n.world = world
        yield n


class Sink:
    """Keys received by a subscription, for waiting on a positive control."""

    def __init__(self) -> None:
        self.keys: list[str] = []
        self.lock = threading.Condition()

    def __call__(self, sample) -> None:
        with self.lock:
            self.keys.append(str(sample.key_expr))
            self.lock.notify_all()

    def wait_for(self, key: str, timeout_s: float = 10.0) -> list[str]:
        deadline = time.monotonic() + timeout_s
        with self.lock:
            while key not in self.keys and time.monotonic() < deadline:
                self.lock.wait(0.05)
            assert key in self.keys, f"the allowed message {key} never came (got {self.keys})"
            return list(self.keys)


def test_credential_files_are_private_and_name_every_process(tmp_path):
    creds = write_credentials(tmp_path / "c", RUN, access.run_identities(5, 2, routers=2))
    assert creds.users == ("world", "supervisor", "monitor", "robots-0", "robots-2", "robots-4", "router-0", "router-1")
    assert stat.S_IMODE(os.stat(creds.folder).st_mode) == 0o700
    for f in creds.folder.iterdir():
        assert stat.S_IMODE(f.stat().st_mode) == 0o600, f
    lines = creds.users_file.read_text().splitlines()
    assert [ln.split(":")[0] for ln in lines] == list(creds.users)
    assert len({ln.split(":")[1] for ln in lines}) == len(lines)  # a password each
    assert read_login(creds.file_of("robots-2"))[::2] == ("robots-2", None)
    zid = read_login(creds.file_of("router-1"))[2]  # a router's fixed Zenoh id
    assert len(zid) == 32 and zid[0] != "0" and int(zid, 16)
    assert load_credentials(creds.folder) == creds
    with pytest.raises(ConfigError, match="not empty"):
        write_credentials(creds.folder, RUN, access.run_identities(5, 2))
    os.chmod(creds.file_of("world"), 0o644)
    with pytest.raises(ConfigError, match="readable by others"):
        read_login(creds.file_of("world"))
    with pytest.raises(ConfigError, match="no credentials"):
        creds.file_of("robots-1")
    # Only the router that dials the hub knows a router by its (unproven) Zenoh id, and only the hub's.
    hub_zid = read_login(creds.file_of("router-0"))[2]
    zid_subjects = {f: [s["zids"] for s in json.loads(f.read_text())["subjects"] if "zids" in s]
                    for f in (creds.access_file_of("router-0"), creds.access_file_of("router-1"))}
    assert zid_subjects == {creds.access_file: [], creds.folder / "access-router-1.json": [[hub_zid]]}


def test_the_rules_deny_by_default_and_give_each_identity_a_policy():
    rules = access.access_control(RUN, access.run_identities(4, 2))
    assert rules["enabled"] is True and rules["default_permission"] == "deny"
    assert [s["usernames"] for s in rules["subjects"]] == [["world"], ["supervisor"], ["monitor"], ["robots-0"],
                                                           ["robots-2"]]
    by_id = {r["id"]: r for r in rules["rules"]}
    assert all(r["permission"] == "allow" for r in rules["rules"])
    robot0 = [by_id[i] for p in rules["policies"] if p["subjects"] == ["s-robots-0"] for i in p["rules"]]
    puts = {k for r in robot0 if r["flows"] == ["ingress"] and "put" in r["messages"] for k in r["key_exprs"]}
    assert f"scout/{RUN}/nbr/*/0/*" in puts and f"scout/{RUN}/nbr/*/1/*" in puts
    assert not any("/2" in k or "clock" in k for k in puts)
    assert access.run_identities(4, 2, extra_groups=((4,),))[-1].user == "robots-4"  # an identity beyond the run
    with pytest.raises(ConfigError, match="two robot processes"):
        access.run_identities(4, 2, extra_groups=((1, 4),))  # robot 1 is robots-0's


def test_no_credentials_or_a_wrong_password_cannot_connect(net, tmp_path):
    with pytest.raises(ConfigError, match="cannot open"):
        with net.client(connect_timeout_s=0.5):
            pass
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"user": "robots-0", "password": "guess"}))
    os.chmod(bad, 0o600)
    with pytest.raises(ConfigError, match="cannot open"):
        with net.client(credentials_file=str(bad), connect_timeout_s=0.5):
            pass
    with net.client("robots-0"):  # the positive control
        pass


def test_a_robot_process_may_speak_only_for_its_own_robots(net):
    """robots-0 holds robots 0 and 1: what it sends as 2, to the clock, or as a token of 2 reaches no one."""
    inbox4, snoop, clock, alive, routed = Sink(), Sink(), Sink(), Sink(), Sink()
    with net.client("robots-4") as r4, net.client("robots-0") as r0, net.client("robots-2") as r2:
        r4.declare_subscriber(keys.nbr_inbox(RUN, 4), inbox4)
        r4.declare_subscriber(keys.clock_key(RUN), clock)
        net.world.declare_subscriber(keys.run_all(RUN), routed)  # everything that reaches the router's routing
        net.world.liveliness().declare_subscriber(keys.alive_all(RUN), alive, history=True)
        r0.declare_subscriber(keys.nbr_inbox(RUN, 5), snoop)  # another robot's inbox: refused
        time.sleep(0.3)  # the declarations reach the router
        for forged in (keys.nbr_key(RUN, 4, 2, "link_update"), keys.nbr_key(RUN, 4, 7, "robot_state"),
                       keys.clock_key(RUN), keys.cmd_key(RUN, 4), keys.truth_key(RUN)):
            r0.put(forged, b"forged")
        t_forged = r0.liveliness().declare_token(keys.alive_key(RUN, "robot", 5))
        t_own = r0.liveliness().declare_token(keys.alive_key(RUN, "robot", 1))
        r2.put(keys.nbr_key(RUN, 5, 2, "link_update"), b"to 5, not for robots-0's eyes")
        r0.put(keys.nbr_key(RUN, 4, 1, "link_update"), b"real")  # after the forged ones, on the same link
        got = inbox4.wait_for(keys.nbr_key(RUN, 4, 1, "link_update"))
        assert got == [keys.nbr_key(RUN, 4, 1, "link_update")]
        assert clock.keys == []
        routed.wait_for(keys.nbr_key(RUN, 4, 1, "link_update"))  # after robots-0's forged puts, on its link
        routed.wait_for(keys.nbr_key(RUN, 5, 2, "link_update"))  # robots-2's, on a link of its own
        assert sorted(routed.keys) == sorted([keys.nbr_key(RUN, 5, 2, "link_update"),
                                              keys.nbr_key(RUN, 4, 1, "link_update")])  # none of the forged
        alive.wait_for(keys.alive_key(RUN, "robot", 1))
        assert keys.alive_key(RUN, "robot", 5) not in alive.keys
        assert [r.ok is not None for r in r0.get(keys.sensor_key(RUN, 0), timeout=2.0)] == [True]
        assert list(r0.get(keys.sensor_key(RUN, 5), timeout=1.0)) == []  # another robot's reading
        time.sleep(0.2)
        assert snoop.keys == []
        del t_forged, t_own


def test_the_monitor_only_reads_and_only_the_supervisor_declares_exits(net):
    seen, alive, watched = Sink(), Sink(), Sink()
    with net.client("monitor") as mon, net.client("supervisor") as sup, net.client("robots-2") as r2:
        net.world.declare_subscriber(keys.run_all(RUN), seen)  # (a session sees its own puts without the router)
        mon.declare_subscriber(keys.est_all(RUN), watched)
        net.world.liveliness().declare_subscriber(keys.alive_all(RUN), alive, history=True)
        time.sleep(0.3)
        mon.put(keys.faults_key(RUN), b"from the monitor")
        t1 = r2.liveliness().declare_token(keys.alive_key(RUN, "exited", 2))  # a key no one else declares
        t2 = mon.liveliness().declare_token(keys.alive_key(RUN, "supervisor", 0))
        t3 = sup.liveliness().declare_token(keys.alive_key(RUN, "exited", 3))
        sup.put(keys.faults_key(RUN), b"from the supervisor")
        r2.put(keys.est_key(RUN, 2), b"estimates")
        seen.wait_for(keys.est_key(RUN, 2))
        watched.wait_for(keys.est_key(RUN, 2))  # the monitor reads
        seen.wait_for(keys.faults_key(RUN))  # the supervisor's (its own link, so in no order with the others)
        time.sleep(0.3)  # the monitor's, put before it, would have come by now
        assert seen.keys.count(keys.faults_key(RUN)) == 1  # the supervisor's only
        alive.wait_for(keys.alive_key(RUN, "exited", 3))
        time.sleep(0.3)  # the tokens declared before it on other links would have come by now
        assert keys.alive_key(RUN, "supervisor", 0) not in alive.keys
        assert keys.alive_key(RUN, "exited", 2) not in alive.keys
        del t1, t2, t3


def test_a_router_needs_rules_with_its_users_and_private_files(tmp_path):
    creds = write_credentials(tmp_path / "c", RUN, access.run_identities(2, 1))
    with pytest.raises(ConfigError, match="go together"):  # users without rules would have every right
        ZenohSettings(mode="router", listen=("tcp/127.0.0.1:1",), users_file=str(creds.users_file))
    os.chmod(creds.users_file, 0o644)
    with pytest.raises(ConfigError, match="open to others"):
        ZenohSettings(mode="router", listen=("tcp/127.0.0.1:1",), users_file=str(creds.users_file),
                      access_file=str(creds.access_file))
    with pytest.raises(ConfigError, match="one robot a process"):
        access.run_identities(4, 0)
