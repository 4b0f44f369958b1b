"""Several hosts: robots on a second router peered with the world's, with the run's credentials and rules."""

from __future__ import annotations

import hashlib
import json
import shutil
import socket
import subprocess
import time
from pathlib import Path

import pytest

from deploy import scenario as scen
from deploy.launch import scout_command, spawn, stop, wait_all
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


def test_two_peered_routers_give_the_same_results_as_one_host(tmp_path):
    """Host A: router A, the world, the supervisor and robots 0-1; host B: router B (peered with A) and
    robots 2-3, started by hand as the README says. The same seed gives the same files as one host."""
    sc = _scenario()
    local = run_mission(sc, tmp_path / "one-host", run_id="mesh")
    assert local["failed"] is None and local["steps_evaluated"] == 30

    creds_dir = tmp_path / "creds"
    made = spawn(scout_command("credentials", "--run", "mesh", "--robots", "4", "--agents-per-process", "2",
                               "--routers", "2", "--out", str(creds_dir)), str(tmp_path / "credentials.log"))
    assert wait_all([made], 60.0) == [0], (tmp_path / "credentials.log").read_text()
    creds = load_credentials(creds_dir)
    a, b = f"unixsock-stream/{tmp_path}/a.sock", f"unixsock-stream/{tmp_path}/b.sock"
    rules = ["--users", str(creds.users_file), "--access", str(creds.access_file)]
    procs = [spawn(scout_command("router", "--listen", a, *rules, "--credentials", str(creds.file_of("router-0"))),
                   str(tmp_path / "router-a.log"))]
    try:
        procs.append(spawn(scout_command("router", "--listen", b, "--connect", a, *rules,
                                         "--credentials", str(creds.file_of("router-1"))),
                           str(tmp_path / "router-b.log")))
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
