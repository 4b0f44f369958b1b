"""Several hosts: robots on a second router peered with the world's, with the run's credentials and rules."""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from deploy import scenario as scen
from deploy.launch import scout_command, spawn, stop, wait_all, wait_for_endpoint
from deploy.run import run_mission
from protocol import keys
from protocol.access import run_identities
from protocol.errors import ConfigError
from protocol.io.credentials import load_credentials, write_credentials
from protocol.io.transport import ZenohSettings, open_session

pytestmark = pytest.mark.process


def _scenario(**mission):
    base = dict(map="procedural:3", robots=4, targets=6, duration_s=30.0, seed=2, log_every_steps=20,
                agents_per_process=2, neighbour_audit="full")
    base.update(mission)
    return scen.from_dict({"mission": base})


def _digest(out: Path) -> tuple[str, str]:
    return tuple(hashlib.sha256((out / f).read_bytes()).hexdigest() for f in ("metrics.csv", "targets.csv"))


def test_two_peered_routers_give_the_same_results_as_one_host_with_or_without_the_rules(tmp_path):
    """Host A: router A, the world, the supervisor and robots 0-1; host B: router B (peered with A) and
    robots 2-3, started by hand as the README says. The same seed gives the same files as one host."""
    sc = _scenario()
    local = run_mission(sc, tmp_path / "one-host", run_id="mesh")
    assert local["failed"] is None and local["steps_evaluated"] == 30
    # Every key the processes use fits the rules: with them switched off, the same files.
    open_run = run_mission(sc, tmp_path / "no-rules", run_id="mesh", access_rules=False)
    assert open_run["failed"] is None and _digest(tmp_path / "no-rules") == _digest(tmp_path / "one-host")

    creds_dir = tmp_path / "creds"
    made = spawn(scout_command("credentials", "--run", "mesh", "--robots", "4", "--agents-per-process", "2",
                               "--routers", "2", "--out", str(creds_dir)), str(tmp_path / "credentials.log"))
    assert wait_all([made], 60.0) == [0], (tmp_path / "credentials.log").read_text()
    creds = load_credentials(creds_dir)
    a, b = f"unixsock-stream/{tmp_path}/a.sock", f"unixsock-stream/{tmp_path}/b.sock"
    def rules(router: str) -> list[str]:
        return ["--users", str(creds.users_file), "--access", str(creds.access_file_of(router)),
                "--credentials", str(creds.file_of(router))]

    procs = [spawn(scout_command("router", "--listen", a, *rules("router-0")), str(tmp_path / "router-a.log"))]
    try:
        wait_for_endpoint(procs[0], a, 120.0)
        procs.append(spawn(scout_command("router", "--listen", b, "--connect", a, *rules("router-1")),
                           str(tmp_path / "router-b.log")))
        wait_for_endpoint(procs[1], b, 120.0)
        scenario_file = tmp_path / "scenario.toml"
        scenario_file.write_text(sc.to_toml())
        procs.append(spawn(scout_command("robot", "--run", "mesh", "--ids", "2,3", "--scenario", str(scenario_file),
                                         "--connect", b, "--credentials", str(creds.file_of("robots-2"))),
                           str(tmp_path / "robots-2.log")))
        two = run_mission(sc, tmp_path / "two-hosts", router_endpoint=a, credentials=creds,
                          remote_robots=frozenset({2, 3}))
        assert wait_all(procs[2:], 30.0) == [0], (tmp_path / "robots-2.log").read_text()[-2000:]
    finally:
        stop(procs)
    assert two["failed"] is None and two["stalled"] is None and two["steps_evaluated"] == 30
    assert len(two["robot_exit_codes"]) == 1  # robots 0-1 only were started by the supervisor
    assert two["neighbour_violations"] == 0
    assert _digest(tmp_path / "two-hosts") == _digest(tmp_path / "one-host")
    assert "robots [2, 3] done" in (tmp_path / "robots-2.log").read_text()


def _certificates(folder: Path) -> None:
    """A test CA, and certificates it signs for `router` and `client` (name: localhost), and a stranger's CA."""
    def run(*args):
        subprocess.run(["openssl", *args], check=True, capture_output=True, cwd=folder)

    ec = ["-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes"]
    for ca in ("ca", "other-ca"):
        run("req", "-x509", *ec, "-keyout", f"{ca}.key", "-out", f"{ca}.pem", "-days", "2", "-subj", f"/CN={ca}")
    (folder / "san.ext").write_text("subjectAltName=DNS:localhost\n")
    for name, ca in (("router", "ca"), ("client", "ca"), ("stranger", "other-ca")):
        run("req", *ec, "-keyout", f"{name}.key", "-out", f"{name}.csr", "-subj", f"/CN={name}")
        run("x509", "-req", "-in", f"{name}.csr", "-CA", f"{ca}.pem", "-CAkey", f"{ca}.key", "-CAcreateserial",
            "-out", f"{name}.pem", "-days", "2", "-extfile", "san.ext")


def _tls_config(folder: Path, name: str, ca: str = "ca") -> str:
    """A user's Zenoh configuration (JSON5) with mutual TLS, the peer's name verified."""
    path = folder / f"{name}.json5"
    path.write_text(json.dumps({"transport": {"link": {"tls": {
        "root_ca_certificate": str(folder / f"{ca}.pem"), "enable_mtls": True, "verify_name_on_connect": True,
        "listen_private_key": str(folder / f"{name}.key"), "listen_certificate": str(folder / f"{name}.pem"),
        "connect_private_key": str(folder / f"{name}.key"), "connect_certificate": str(folder / f"{name}.pem")}}}}))
    return str(path)


@pytest.mark.skipif(shutil.which("openssl") is None, reason="needs openssl to make the test's certificates")
def test_tls_endpoints_with_mutual_tls_pass_through_to_zenoh(tmp_path):
    _certificates(tmp_path)
    creds = write_credentials(tmp_path / "creds", "tls", run_identities(2, 1))
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        endpoint = f"tls/localhost:{s.getsockname()[1]}"
    router = ZenohSettings(mode="router", listen=(endpoint,), users_file=str(creds.users_file),
                           access_file=str(creds.access_file), config_file=_tls_config(tmp_path, "router"))

    def client(name: str, ca: str = "ca"):
        return open_session(ZenohSettings(mode="client", connect=(endpoint,), config_file=_tls_config(tmp_path, name, ca),
                                          credentials_file=str(creds.file_of("robots-0"))), connect_timeout_s=1.0)

    got: list[bytes] = []
    with open_session(router) as world:
        world.declare_subscriber(keys.est_all("tls"), lambda s: got.append(s.payload.to_bytes()))
        with client("client") as robot:
            robot.put(keys.est_key("tls", 0), b"over mutual TLS")
            deadline = time.monotonic() + 10
            while not got and time.monotonic() < deadline:
                time.sleep(0.02)
        assert got == [b"over mutual TLS"]
        with pytest.raises(ConfigError, match="cannot open"):  # a certificate of another CA is refused
            with client("stranger", ca="other-ca"):
                pass


NETNS_SCRIPT = r"""
set -u
# Inside a new user and network namespace (host A); host B is a second network namespace, joined to A by a
# veth pair with addresses of these two test hosts only. Exit 77: the machine does not allow the set-up.
# At the end every job is asked to stop, and killed if it has not within 10 s (a hung one must not hang the test).
trap 'kill $(jobs -p) 2>/dev/null; for _ in $(seq 100); do [ -z "$(jobs -pr)" ] && break; sleep 0.1; done
      kill -9 $(jobs -p) 2>/dev/null; wait' EXIT
ip link set lo up || exit 77
unshare -n sleep 600 & B=$!
# host B exists once its process has left A's network namespace (a busy machine can take a while)
for _ in $(seq 300); do [ "$(readlink /proc/$B/ns/net)" != "$(readlink /proc/self/ns/net)" ] && break; sleep 0.1; done
[ "$(readlink /proc/$B/ns/net)" != "$(readlink /proc/self/ns/net)" ] || exit 77
ip link add va type veth peer name vb netns $B || exit 77
ip addr add 10.77.0.1/24 dev va && ip link set va up || exit 77
nsenter -t $B -n sh -c 'ip link set lo up && ip addr add 10.77.0.2/24 dev vb && ip link set vb up' || exit 77
nsenter -t $B -n ping -c 1 -W 2 10.77.0.1 >/dev/null 2>&1 || true
S="$PY -m deploy.cli"
$S credentials --run netns --robots 4 --agents-per-process 2 --routers 2 --out "$D/creds" || exit 1
U="--users $D/creds/users.txt"
$S router --listen tcp/10.77.0.1:7447 $U --access "$D/creds/access.json" --credentials "$D/creds/router-0.json" \
    > "$D/router-a.log" 2>&1 &
nsenter -t $B -n $S router --listen tcp/10.77.0.2:7447 --connect tcp/10.77.0.1:7447 $U \
    --access "$D/creds/access-router-1.json" --credentials "$D/creds/router-1.json" > "$D/router-b.log" 2>&1 &
nsenter -t $B -n $S robot --run netns --ids 2,3 --scenario "$D/scenario.toml" --connect tcp/10.77.0.2:7447 \
    --credentials "$D/creds/robots-2.json" > "$D/robots-2.log" 2>&1 &
$S run --router tcp/10.77.0.1:7447 --credentials "$D/creds" --remote-robots 2,3 --scenario "$D/scenario.toml" \
    --out "$D/two-hosts" > "$D/run.log" 2>&1
"""


def test_two_hosts_in_network_namespaces_give_the_same_results_as_one(tmp_path):
    """The same, across two network namespaces made by the test (a veth pair between them, TCP, credentials)."""
    if shutil.which("unshare") is None or shutil.which("nsenter") is None or shutil.which("ip") is None:
        pytest.skip("needs unshare, nsenter and ip (util-linux, iproute2) to make the test's network namespaces")
    probe = subprocess.run(["unshare", "-rn", "true"], capture_output=True)
    if probe.returncode != 0:
        pytest.skip(f"this machine does not allow unprivileged network namespaces: {probe.stderr.decode()[:200]}")
    # A robot that never comes is a stall the run reports (stall timeout + start-up allowance), well
    # before the test gives up on the script.
    sc = _scenario(stall_timeout_s=60.0)
    (tmp_path / "scenario.toml").write_text(sc.to_toml())
    local = run_mission(sc, tmp_path / "one-host", run_id="netns")
    env = {**os.environ, "PY": sys.executable, "D": str(tmp_path), "PYTHONPATH": str(Path(__file__).parents[1])}
    def logs() -> dict[str, str]:
        return {f: (tmp_path / f).read_text()[-1500:] for f in ("run.log", "robots-2.log", "router-a.log",
                                                                "router-b.log") if (tmp_path / f).exists()}
    try:
        done = subprocess.run(["unshare", "-rn", "bash", "-c", NETNS_SCRIPT], env=env, capture_output=True,
                              timeout=300, cwd=Path(__file__).parents[1])
    except subprocess.TimeoutExpired:
        pytest.fail(f"the two-host run did not end in 300 s: {logs()}")
    if done.returncode == 77:
        pytest.skip(f"this machine does not allow a veth pair between network namespaces: {done.stderr.decode()[:300]}")
    assert done.returncode == 0, (done.stderr.decode()[-2000:], logs())
    two = json.loads((tmp_path / "two-hosts" / "summary.json").read_text())
    assert two["failed"] is None and two["stalled"] is None and two["steps_evaluated"] == local["steps_evaluated"]
    assert _digest(tmp_path / "two-hosts") == _digest(tmp_path / "one-host")


def test_a_run_whose_credentials_or_placement_cannot_work_is_refused_before_anything_starts(tmp_path):
    sc = _scenario()  # 4 robots, 2 a process
    two_robots = write_credentials(tmp_path / "c2", "mesh", run_identities(2, 2))
    four = write_credentials(tmp_path / "c4", "mesh", run_identities(4, 2))
    cases = [
        (dict(credentials=two_robots, router_endpoint="unixsock-stream/x"), "no credentials for robots-2"),
        (dict(credentials=four, run_id="other"), "for run 'mesh'"),
        (dict(credentials=four, access_rules=False), "choose one"),
        (dict(remote_robots=frozenset({2, 3})), "through a router"),
        (dict(remote_robots=frozenset({3}), router_endpoint="unixsock-stream/x", credentials=four), "whole processes"),
        (dict(router_endpoint="unixsock-stream/x"), "needs the run's credentials"),
    ]
    for n, (kwargs, message) in enumerate(cases):
        with pytest.raises(ConfigError, match=message):
            run_mission(sc, tmp_path / f"out{n}", **kwargs)
        assert not (tmp_path / f"out{n}").exists()
