"""Authentication and access control (`sguide up --secure`, services/secure.py): real Zenoh
routers on 127.0.0.1 (free ports, multicast off) with usrpwd auth and the generated ACL,
real client sessions with the generated credentials files, a TLS link between two routers
with certificates made by the openssl CLI, and a short secure `sguide up` run."""

from __future__ import annotations

import json
import re
import shutil
import signal
import stat
import subprocess
import sys
import threading
import time
import uuid
from collections.abc import Iterator
from pathlib import Path

import pytest
import zenoh
from helpers import end_process, free_port, kill_stack, wait_until

from sguide import deploy
from sguide.common.config import BusConfig
from sguide.common.transport import bus, keys
from sguide.services.secure import Secrets, access_control, write_secrets
from sguide.services.stack_watch import connect_watch
from sguide.services.supervisor_conf import socket_path

SHIPPED_SECURE_ROUTER = deploy.ROOT / "zenoh" / "router-secure.json5"


def private(path: Path) -> bool:
    return stat.S_IMODE(path.stat().st_mode) == 0o600


class SecureRouter:
    """A router opened in this process from a run's generated router.json5."""

    def __init__(self, tmp_path: Path, actors: int = 2) -> None:
        self.run_id = f"sec-{uuid.uuid4().hex[:8]}"
        self.endpoint = f"tcp/127.0.0.1:{free_port()}"
        self.secrets: Secrets = write_secrets(tmp_path, self.run_id, self.endpoint, actors)
        base = bus.load_zenoh_file(self.secrets.router, "router config")
        self.session = zenoh.open(bus.zenoh_config("router", listen=[self.endpoint], base=base))

    def bus(self, role: str | None, **overrides: object) -> BusConfig:
        fields: dict[str, object] = {
            "run_id": self.run_id,
            "connect": [self.endpoint],
            "connect_timeout_ms": 5000,
            "credentials": str(self.secrets.credentials(role)) if role else "",
        }
        fields.update(overrides)
        return BusConfig(**fields)


@pytest.fixture
def secure_router(tmp_path: Path) -> Iterator[SecureRouter]:
    router = SecureRouter(tmp_path)
    try:
        yield router
    finally:
        router.session.close()


def open_within(cfg: BusConfig, seconds: float) -> object:
    """open_bus_session's session or exception, failing the test if it takes longer."""
    result: dict[str, object] = {}

    def attempt() -> None:
        try:
            result["value"] = bus.open_bus_session(cfg)
        except Exception as e:
            result["value"] = e

    t = threading.Thread(target=attempt, daemon=True)
    t.start()
    t.join(seconds)
    assert "value" in result, f"opening a session hung for more than {seconds} s"
    return result["value"]


def test_secrets_are_private_zenoh_configs_with_one_user_per_role(tmp_path: Path) -> None:
    secrets = write_secrets(tmp_path, "run1", "tcp/127.0.0.1:7447", actors=3)
    assert stat.S_IMODE(secrets.directory.stat().st_mode) == 0o700
    assert secrets.roles == [
        "replay",
        "learner",
        "evaluator",
        "status",
        "actor-0",
        "actor-1",
        "actor-2",
    ]
    users = (secrets.directory / "users.txt").read_text().splitlines()
    assert [line.split(":")[0] for line in users] == secrets.roles
    passwords = {line.split(":", 1)[1] for line in users}
    assert len(passwords) == len(secrets.roles) and all(len(p) >= 24 for p in passwords)
    for role in secrets.roles:
        path = secrets.credentials(role)
        assert private(path), f"{path} is not mode 0600"
        cfg = zenoh.Config.from_file(str(path))
        assert json.loads(cfg.get_json("transport/auth/usrpwd/user")) == role
        assert json.loads(cfg.get_json("connect/endpoints")) == ["tcp/127.0.0.1:7447"]
    assert private(secrets.directory / "users.txt") and private(secrets.router)
    router = zenoh.Config.from_file(str(secrets.router))
    assert json.loads(router.get_json("access_control/default_permission")) == "deny"
    # A second start makes new passwords (per-run credentials) and keeps the files private.
    again = write_secrets(tmp_path, "run1", "tcp/127.0.0.1:7447", actors=3)
    assert set((again.directory / "users.txt").read_text().splitlines()).isdisjoint(users)
    assert private(again.credentials("learner"))


@pytest.mark.slow
def test_no_or_wrong_credentials_are_refused_naming_the_file(
    secure_router: SecureRouter, tmp_path: Path
) -> None:
    # A client that waits for its router (-1) must not wait for ever on a refusal.
    refused = open_within(secure_router.bus(None, connect_timeout_ms=-1), 30)
    assert isinstance(refused, bus.SessionRefused), refused
    assert "no credentials" in str(refused) and "--credentials" in str(refused)
    assert secure_router.endpoint in str(refused)

    wrong = tmp_path / "wrong.json5"
    text = secure_router.secrets.credentials("actor-0").read_text()
    wrong.write_text(re.sub(r'"password": "[^"]+"', '"password": "not-the-password"', text))
    refused = open_within(secure_router.bus(None, credentials=str(wrong)), 30)
    assert isinstance(refused, bus.SessionRefused), refused
    assert str(wrong) in str(refused) and "zenoh said" in str(refused)

    with pytest.raises(ValueError, match=r"credentials file '.*missing\.json5' does not exist"):
        bus.bus_zenoh_config(secure_router.bus(None, credentials=str(tmp_path / "missing.json5")))

    # The right file connects.
    session = open_within(secure_router.bus("actor-0"), 30)
    assert isinstance(session, zenoh.Session), session
    session.close()


@pytest.mark.slow
def test_cli_with_wrong_credentials_exits_non_zero_naming_the_file(
    secure_router: SecureRouter, tmp_path: Path
) -> None:
    wrong = tmp_path / "status-wrong.json5"
    text = secure_router.secrets.credentials("status").read_text()
    wrong.write_text(re.sub(r'"password": "[^"]+"', '"password": "nope"', text))
    base = [sys.executable, "-m", "sguide.cli"]
    where = ["--run-id", secure_router.run_id, "--connect", secure_router.endpoint]
    done = subprocess.run(
        [*base, "status", *where, "--credentials", str(wrong)],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert done.returncode == 1, done
    assert str(wrong) in done.stderr and "refused" in done.stderr, done.stderr
    done = subprocess.run(
        [*base, "replay", *where, "--credentials", str(tmp_path / "none.json5")],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert done.returncode == 2, done
    assert "none.json5" in done.stderr and "does not exist" in done.stderr, done.stderr
    done = subprocess.run(
        [*base, "replay", *where, "--credentials", str(wrong), "--set", "viz.sink=off"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert done.returncode == 1, done
    assert str(wrong) in done.stderr and "refused" in done.stderr, done.stderr


def received(inbox: bus.Inbox, seconds: float) -> list[bytes]:
    out: list[bytes] = []
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        out += [r.payload for r in inbox.drain()]
        time.sleep(0.02)
    return out


def test_each_role_sends_only_what_the_key_table_gives_it(secure_router: SecureRouter) -> None:
    run = secure_router.run_id
    sessions = {
        role: bus.open_bus_session(secure_router.bus(role))
        for role in ("learner", "replay", "actor-0")
    }
    learner, replay, actor = sessions["learner"], sessions["replay"], sessions["actor-0"]
    try:
        weights = bus.Inbox.latest(learner, keys.weights(run))
        transitions = bus.Inbox.subscribe(replay, keys.transitions(run))
        time.sleep(0.5)
        # An actor cannot put weights: the learner's subscriber never sees them ...
        actor.put(keys.weights(run), b"forged weights")
        # ... nor transitions under another actor's id; its own arrive.
        actor.put(keys.transitions(run, 1), b"as actor 1")
        actor.put(keys.transitions(run, 0), b"as actor 0")
        assert received(weights, 1.0) == []
        assert received(transitions, 0.5) == [b"as actor 0"]
        # The learner's weights arrive, also at a late joiner with actor credentials.
        publisher = bus.LatestPublisher(learner, keys.weights(run))
        publisher.put(b"learner weights")
        assert received(weights, 1.0) == [b"learner weights"]
        late = bus.Inbox.latest(actor, keys.weights(run))
        wait_until("the cached weights at the actor", lambda: late.newest() is not None, 10)

        # Only the replay answers sample queries: an actor's queryable is refused.
        forged = bus.QueryInbox(actor, keys.replay_sample(run))
        time.sleep(0.3)
        assert bus.query(learner, keys.replay_sample(run), b"q", timeout=1.0) == []
        forged.close()
        real = bus.QueryInbox(replay, keys.replay_sample(run))
        time.sleep(0.3)
        pending = bus.start_query(learner, keys.replay_sample(run), b"q", timeout=5.0)
        q = real.recv(5.0)
        assert q is not None
        q.reply(q.key_expr, b"sample")
        q.drop()
        assert [r.payload for r in pending.result()] == [b"sample"]
        real.close()
        for inbox in (weights, transitions, late):
            inbox.close()
        publisher.close()
    finally:
        for session in sessions.values():
            session.close()


def make_certificates(directory: Path) -> dict[str, Path]:
    """A CA and a router certificate for 127.0.0.1 / localhost (the deploy/README.md recipe)."""
    if shutil.which("openssl") is None:
        pytest.fail("the openssl CLI is needed to make test certificates")
    d = directory
    ec = ["-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes"]

    def openssl(*args: str) -> None:
        subprocess.run(["openssl", *args], cwd=d, check=True, capture_output=True, timeout=60)

    openssl(
        "req",
        "-x509",
        *ec,
        "-keyout",
        "ca.key",
        "-out",
        "ca.pem",
        "-days",
        "2",
        "-subj",
        "/CN=test-ca",
    )
    openssl("req", *ec, "-keyout", "router.key", "-out", "router.csr", "-subj", "/CN=localhost")
    (d / "san.cnf").write_text("subjectAltName=DNS:localhost,IP:127.0.0.1\n")
    openssl(
        "x509", "-req", "-in", "router.csr", "-CA", "ca.pem", "-CAkey", "ca.key",
        "-CAcreateserial", "-out", "router.pem", "-days", "2", "-extfile", "san.cnf",
    )  # fmt: skip
    return {"ca": d / "ca.pem", "cert": d / "router.pem", "key": d / "router.key"}


@pytest.mark.slow
def test_shipped_secure_router_config_meshes_two_routers_over_tls(tmp_path: Path) -> None:
    tls = make_certificates(tmp_path)
    users = tmp_path / "users.txt"
    users.write_text("router-b:b-password\n")
    a_endpoint = f"tls/127.0.0.1:{free_port()}"
    a_cfg = bus.load_zenoh_file(SHIPPED_SECURE_ROUTER, "router config")
    for key, value in {
        "transport/auth/usrpwd/dictionary_file": str(users),
        "transport/link/tls/root_ca_certificate": str(tls["ca"]),
        "transport/link/tls/listen_certificate": str(tls["cert"]),
        "transport/link/tls/listen_private_key": str(tls["key"]),
    }.items():
        a_cfg.insert_json5(key, json.dumps(value))
    router_a = zenoh.open(bus.zenoh_config("router", listen=[a_endpoint], base=a_cfg))
    b_cfg = zenoh.Config()
    b_cfg.insert_json5("transport/link/tls/root_ca_certificate", json.dumps(str(tls["ca"])))
    b_cfg.insert_json5(
        "transport/auth/usrpwd", json.dumps({"user": "router-b", "password": "b-password"})
    )
    router_b = zenoh.open(
        bus.zenoh_config("router", connect=[a_endpoint], connect_timeout_ms=5000, base=b_cfg)
    )
    try:
        key = keys.transitions("exp1", 0)
        with bus.Inbox.subscribe(router_a, key) as inbox:
            wait_until("the TLS link", lambda: len(router_b.info.routers_zid()) == 1, 10)
            time.sleep(0.3)
            router_b.put(key, b"over tls")
            assert received(inbox, 1.0) == [b"over tls"]
    finally:
        router_b.close()
        router_a.close()


@pytest.mark.slow
def test_secure_up_trains_with_private_secrets(tmp_path: Path) -> None:
    run_id, port = f"secup-{uuid.uuid4().hex[:8]}", free_port()
    run_dir = tmp_path / "runs" / run_id
    mark = str(socket_path(run_dir))
    fast = ["--set", "replay.min_size=200", "--set", "viz.sink=off"]
    proc = subprocess.Popen(
        [sys.executable, "-m", "sguide.cli", "up", "--secure", "--actors", "1"]
        + ["--run-id", run_id, "--port", str(port), "--every", "1", *fast],
        cwd=tmp_path,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    lines: list[str] = []
    reader = threading.Thread(target=lambda: lines.extend(proc.stdout), daemon=True)
    reader.start()
    secrets = run_dir / "secrets"
    opened = None
    try:
        endpoint = f"tcp/127.0.0.1:{port}"

        def router_up() -> bool:
            nonlocal opened
            assert proc.poll() is None, "".join(lines)
            if (secrets / "status.json5").is_file():
                opened = opened or connect_watch(
                    endpoint, run_id, 2.0, str(secrets / "status.json5")
                )
            return opened is not None

        wait_until("the secure router", router_up, 90, details=lambda: "".join(lines))
        watch = opened[1]
        wait_until(
            "the learner stepping",
            lambda: (watch.snapshot()["learner_step"] or 0) > 0,
            180,
            watch.update,
            lambda: "".join(lines),
        )
        every_service = {("actor", "0"), ("replay", "0"), ("learner", "0"), ("evaluator", "0")}
        wait_until(
            "every service alive and the actor on learner weights",
            lambda: (
                every_service <= watch.alive
                and (watch.snapshot()["actors"].get("0", {}).get("weight_version") or 0) > 0
            ),
            60,
            watch.update,
            lambda: f"{watch.alive} {watch.snapshot()}",
        )
        step = watch.snapshot()["learner_step"]
        wait_until(
            "the learner step advancing",
            lambda: watch.snapshot()["learner_step"] > step,
            60,
            watch.update,
        )
        for f in ("replay", "learner", "evaluator", "status", "actor-0", "router", "users"):
            path = secrets / (f"{f}.txt" if f == "users" else f"{f}.json5")
            assert private(path), f"{path} is not mode 0600"
        # Without credentials, the same router refuses a session.
        assert connect_watch(endpoint, run_id, 2.0) is None
        # No password reached the logs or the output.
        passwords = [ln.split(":", 1)[1] for ln in (secrets / "users.txt").read_text().split()]
        logs = "".join(lines) + "".join(
            p.read_text(errors="replace") for p in (run_dir / "logs").glob("*.log")
        )
        assert not any(pw in logs for pw in passwords)
        opened[1].close()
        opened[0].close()
        opened = None
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(120) == 0, "".join(lines)
    finally:
        if opened is not None:
            opened[1].close()
            opened[0].close()
        end_process(proc, signal.SIGTERM, 60)
        kill_stack(mark)


def test_shipped_router_acl_is_the_generated_one() -> None:
    shipped = zenoh.Config.from_file(str(SHIPPED_SECURE_ROUTER))
    roles = ["replay", "learner", "evaluator", "status", *(f"actor-{i}" for i in range(4))]
    generated = zenoh.Config()  # zenoh fills in the same defaults on both sides
    generated.insert_json5(
        "access_control", json.dumps(access_control("exp1", roles, relays=["router-b"]))
    )
    assert shipped.get_json("access_control") == generated.get_json("access_control")
