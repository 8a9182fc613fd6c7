"""Bus security: per-role logins, the default-deny policy generated from the topic registry, TLS.

Everything runs on loopback with an in-process router on a free port; the foreign sessions are the
issue-16 campaign: an authenticated user authorised for nothing (and a viewer, authorised to look
only) put every message type on its key, answer the planner's query and fake liveliness; nothing
reaches the stack, whose own traffic goes on.  Without credentials, with a wrong password or as an
unknown user, a session cannot even connect.
"""

from __future__ import annotations

import argparse
import json
import os
import stat
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import pytest
import zenoh

from hopper_cli.main import main as hopper
from shared import messages as m
from shared import security
from shared import topics as t
from shared.errors import ConfigError, HopperError
from shared.runtime import Service, alive_services, query_status
from shared.zenoh_config import ZenohSettings, config_dict, free_loopback_port, make_config, open_session
from tests.test_messages import example

REPO = Path(__file__).resolve().parents[1]
INTRUDER = "intruder"  # logs in (its line is added to the router's dictionary) but no policy names it
PUT_TOPICS = [tp for tp in t.ALL if tp.msg is not None and tp.kind not in ("query", "liveliness")]


def _key(tp: t.Topic) -> str:
    return tp.key(None, **{p: "can0" if p == "channel" else "controller" for p in ("channel", "service")
                           if "{" + p + "}" in tp.suffix})


@pytest.fixture(scope="module")
def creds(tmp_path_factory: pytest.TempPathFactory) -> security.Security:
    sec = security.init(tmp_path_factory.mktemp("bus") / "security")
    with sec.dictionary.open("a") as f:
        f.write(f"{INTRUDER}:letmein\n")
    return sec


def _intruder_settings(port: int, sec: security.Security) -> dict[str, Any]:
    cfg = config_dict(ZenohSettings(connect=(f"tcp/127.0.0.1:{port}",)))
    cfg["transport"] = {"auth": {"usrpwd": {"user": INTRUDER, "password": "letmein"}}}
    return cfg


@dataclass
class Bus:
    port: int
    sec: security.Security
    router: Service

    def settings(self, **kw: Any) -> ZenohSettings:
        return ZenohSettings(connect=(f"tcp/127.0.0.1:{self.port}",), security=self.sec, **kw)

    def foreign(self, cfg: dict[str, Any] | None = None) -> zenoh.Session:
        """A session opened straight from a zenoh config (as any process on the machine could)."""
        return zenoh.open(zenoh.Config.from_json5(json.dumps(cfg or _intruder_settings(self.port, self.sec))))

    def gone(self, zid: str) -> bool:
        """The router no longer has a session from ``zid`` (so it has handled all that session sent)."""
        for rep in self.router.session.get(f"@/{self.router.session.zid()}/router", timeout=2.0):
            if rep.ok is not None:
                return zid not in rep.ok.payload.to_string()
        return False


@pytest.fixture
def bus(creds: security.Security) -> Iterator[Bus]:
    port = free_loopback_port()
    with Service("router", replace(ZenohSettings.router(port), security=creds)) as router:
        yield Bus(port, creds, router)


# ------------------------------------------------------------------------------------------ policy
def test_every_topic_has_its_access_row_and_a_writer() -> None:
    assert set(t.ACCESS) == {tp.name for tp in t.ALL}
    for name, access in t.ACCESS.items():
        assert access.writers, name
        assert set(access.writers) | set(access.readers) <= set(t.ROLES), name


def test_who_may_move_the_robot() -> None:
    """The issue's pins: commands, joint state, sim tick/truth/CAN, plans, course and stop."""
    w = {name: set(a.writers) for name, a in t.ACCESS.items()}
    assert w["joint_command"] == {"controller"}
    assert w["joint_state"] - {"replay"} == {"motor_bridge"}
    assert w["sim_tick"] == {"sim"} and w["sim_truth"] - {"replay"} == {"sim"}
    assert "sim" in w["can_frames"] and w["can_frames"] <= {"sim", "motor_bridge"}
    assert w["plan"] - {"replay"} == {"planner"} and w["plan_query"] == {"planner"}
    assert w["course"] - {"replay"} == {"operator"} and w["stop"] - {"replay"} == {"operator"}
    assert w["sim_control"] == {"operator"}
    assert "replay" not in security.DEPLOYMENT_ROLES  # a robot deployment has no replay login


def test_generated_policy_grants_puts_only_to_the_registry_writers() -> None:
    grants = security.grants("leg1")
    acl = security.acl_config("leg1")
    assert acl["default_permission"] == "deny" and acl["enabled"] is True
    assert {s["id"] for s in acl["subjects"]} == set(t.ROLES)
    for role, triples in grants.items():
        for flow, msg, key in triples:
            if flow != "ingress" or msg not in ("put", "delete", "declare_queryable", "reply", "liveliness_token"):
                continue  # reading and learning who listens are the other grants
            tp = t.topic_for_key(key.replace("$*", "x"), "leg1")
            assert tp is not None, (role, key)
            assert role in t.ACCESS[tp.name].writers, (role, msg, key)
    for tp in t.ALL:  # every writer can write its topic
        for role in t.ACCESS[tp.name].writers:
            assert any(f == "ingress" and tp.name == getattr(t.topic_for_key(k.replace("$*", "x"), "leg1"), "name", "")
                       for f, _, k in grants[role]), (role, tp.name)
    # each role's status and token only on its own name
    assert ("ingress", "liveliness_token", "hopper/leg1/alive/controller") in grants["controller"]
    assert not any(k == "hopper/leg1/alive/motor_bridge" and msg == "liveliness_token" and f == "ingress"
                   for f, msg, k in grants["controller"])


# ------------------------------------------------------------------------------------------ login
def test_without_credentials_a_wrong_password_or_an_unknown_user_cannot_connect(bus: Bus) -> None:
    ep = f"tcp/127.0.0.1:{bus.port}"
    with pytest.raises(HopperError, match="wants credentials"):
        open_session(ZenohSettings(connect=(ep,), security=None))
    for user, pw in (("controller", "wrong-password"), ("nobody", "x"), ("controller", "")):
        cfg = config_dict(ZenohSettings(connect=(ep,)))
        cfg["transport"] = {"auth": {"usrpwd": {"user": user, "password": pw}}}
        with pytest.raises(zenoh.ZError):
            bus.foreign(cfg)
    with open_session(bus.settings(), "controller") as ok:  # the right one gets in
        assert "router" in alive_services(ok)


def test_foreign_session_puts_every_message_type_and_nothing_is_delivered(bus: Bus,
                                                                         wait_until: Callable[..., Any]) -> None:
    """An intruder (logged in, authorised for nothing) and a viewer put each message type on its key:
    0 delivered to anyone; their queryable, tokens and subscriptions do nothing; the stack's traffic goes on."""
    with Service("recorder", bus.settings()) as rec, Service("motor_bridge", bus.settings()) as bridge, \
            Service("controller", bus.settings()) as ctl, Service("planner", bus.settings()) as planner, \
            Service("estimator", bus.settings()) as est, Service("viewer", bus.settings()) as viewer:
        seen: list[tuple[str, Any]] = []
        rec.session.declare_subscriber("hopper/**", lambda s: seen.append((str(s.key_expr), s.payload.to_bytes())))
        commands = bridge.fifo(t.JOINT_COMMAND)
        planner.queryable(t.PLAN_QUERY, lambda q: replace(example(m.Plan), plan_id=1))
        cmd_pub = ctl.publisher(t.JOINT_COMMAND)
        wait_until(cmd_pub.has_subscribers, timeout=10.0, what="the bridge's subscription")

        intruder, spy = bus.foreign(), bus.foreign()
        spied: list[str] = []  # a second intruder session listens for anything the stack says
        spy.declare_subscriber("hopper/**", lambda s: spied.append(str(s.key_expr)))
        spy.liveliness().declare_subscriber("hopper/**", lambda s: spied.append(str(s.key_expr)), history=True)
        forged = replace(example(m.Plan), plan_id=9999)
        intruder.declare_queryable(t.PLAN_QUERY.key(), lambda q: q.reply(q.key_expr, m.encode(forged)))
        # liveliness of services that are not there (a dead one's, say): neither token may show
        tokens = [intruder.liveliness().declare_token(t.ALIVE.key(service="sim")),
                  viewer.session.liveliness().declare_token(t.ALIVE.key(service="operator"))]
        sent = 0
        for rnd in range(5):
            for tp in PUT_TOPICS:
                payload = m.encode(example(tp.msg))  # type: ignore[arg-type]
                intruder.put(_key(tp), payload)
                viewer.session.put(_key(tp), payload)
                sent += 2
            cmd_pub.put(replace(example(m.JointCommand), seq=rnd))  # the stack's own traffic meanwhile
        replies = [r.ok for r in est.session.get(t.PLAN_QUERY.key(), timeout=5.0) if r.ok is not None]
        assert [m.decode(r.payload.to_bytes(), m.Plan).plan_id for r in replies] == [1]  # never the forged plan
        intruder_zid = str(intruder.zid())
        intruder.close()
        wait_until(lambda: bus.gone(intruder_zid), timeout=10.0, what="the router to drop the intruder")
        wait_until(lambda: commands.qsize() >= 5, timeout=10.0, what="the controller's commands")
        # a round trip through the router after all the foreign traffic: anything forwarded is in by now
        assert {s.service for s in query_status(viewer.session, timeout=2.0)} >= {"controller", "motor_bridge"}
        got = [commands.get_nowait().seq for _ in range(commands.qsize())]
        assert got == [0, 1, 2, 3, 4]  # the controller's, in order, and nothing else
        foreign = [k for k, payload in seen if k != t.JOINT_COMMAND.key()]
        assert foreign == [] and len(seen) == 5, seen[:5]
        assert spied == []
        alive = alive_services(rec.session, timeout=2.0)
        assert {"controller", "motor_bridge", "planner"} <= alive and not {"sim", "operator"} & alive, alive
        assert sent == 2 * 5 * len(PUT_TOPICS)
        assert [r for r in spy.get("hopper/**", timeout=1.0) if r.ok is not None] == []  # no status either
        for tok in tokens:
            tok.undeclare()
        spy.close()


def test_viewer_status_and_echo_work_for_an_authorised_operator(bus: Bus, capsys: pytest.CaptureFixture[str],
                                                                wait_until: Callable[..., Any]) -> None:
    ep = f"tcp/127.0.0.1:{bus.port}"
    with Service("controller", bus.settings()) as ctl:
        assert hopper(["status", "--connect", ep, "--security-dir", str(bus.sec.dir), "--timeout", "2"]) == 0
        out = capsys.readouterr().out
        assert "controller" in out and "router" in out
        assert hopper(["status", "--connect", ep, "--insecure", "--timeout", "1"]) == 2
        assert "wants credentials" in capsys.readouterr().err
        pub = ctl.publisher(t.CONTROLLER_EVENTS)
        cfg = zenoh.Config.from_json5(json.dumps(config_dict(bus.settings(user="viewer"))))
        with zenoh.open(cfg) as cli:  # what `zenoh --config FILE subscribe` does with the generated file
            got: list[str] = []
            cli.declare_subscriber("hopper/**", lambda s: got.append(str(s.key_expr)))
            wait_until(pub.has_subscribers, timeout=10.0, what="the viewer's subscription")
            pub.put(example(m.ControllerEvent))
            wait_until(lambda: got, timeout=10.0, what="the event at the viewer")
            assert got == [t.CONTROLLER_EVENTS.key()]


# ------------------------------------------------------------------------------------------ credentials
def test_init_makes_private_files_outside_the_repo_and_refuses_open_ones(tmp_path: Path) -> None:
    d = tmp_path / "sec"
    sec = security.init(d)
    assert stat.S_IMODE(d.stat().st_mode) == 0o700
    for f in d.iterdir():
        assert stat.S_IMODE(f.stat().st_mode) == 0o600, f
    assert {f"{r}.password" for r in security.DEPLOYMENT_ROLES} <= {f.name for f in d.iterdir()}
    assert not (d / "replay.password").exists()
    users = dict(line.split(":", 1) for line in sec.dictionary.read_text().splitlines())
    assert set(users) == set(security.DEPLOYMENT_ROLES) and users["controller"] == sec.password("controller")
    assert len(set(users.values())) == len(users)  # one password per role
    assert REPO not in security.DEFAULT_DIR.parents
    with pytest.raises(HopperError, match="already holds"):
        security.init(d)
    os.chmod(sec.password_file("controller"), 0o644)
    with pytest.raises(HopperError, match="open to other users"):
        sec.password("controller")
    with pytest.raises(HopperError, match="missing"):
        security.Security(tmp_path / "none").password("controller")


def test_security_cli(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    d = tmp_path / "s"
    assert hopper(["security", "init", "--dir", str(d), "--with-replay", "--tls-host", "robot.local"]) == 0
    assert (d / "replay.password").exists()
    assert hopper(["security", "init", "--dir", str(d)]) == 2
    assert "already holds" in capsys.readouterr().err
    out = tmp_path / "zenoh.json5"
    assert hopper(["security", "zenoh-config", "--user", "viewer", "--dir", str(d), "-o", str(out)]) == 0
    assert stat.S_IMODE(out.stat().st_mode) == 0o600
    cfg = zenoh.Config.from_file(str(out))
    assert json.loads(cfg.get_json("transport/auth/usrpwd/user")) == "viewer"
    assert cfg.get_json("scouting/multicast/enabled") == "false"
    capsys.readouterr()
    assert hopper(["security", "policy", "--role", "controller"]) == 0
    assert "ingress put                            hopper/controller/command" in capsys.readouterr().out


# ------------------------------------------------------------------------------------------ config builder
def test_builder_puts_login_everywhere_and_policy_on_listeners(creds: security.Security) -> None:
    client = config_dict(ZenohSettings(security=creds, user="controller"))
    assert client["transport"]["auth"]["usrpwd"]["user"] == "controller" and "access_control" not in client
    assert "dictionary_file" not in client["transport"]["auth"]["usrpwd"]
    router = config_dict(replace(ZenohSettings.router(7447), security=creds, user="router"))
    assert router["access_control"]["default_permission"] == "deny"
    assert router["transport"]["auth"]["usrpwd"]["dictionary_file"] == str(creds.dictionary)
    peer = config_dict(ZenohSettings(mode="peer", connect=(), listen=("tcp/127.0.0.1:7448",), security=creds,
                                     user="motor_bridge"))  # a direct peer link's listener enforces it too
    assert peer["access_control"] == security.acl_config(None)
    with pytest.raises(ConfigError, match="role"):
        config_dict(ZenohSettings(security=creds, user=None))
    for ep in ("tcp/192.0.2.2:7447", "tcp/0.0.0.0:7447", "ws/192.0.2.2:7447"):
        with pytest.raises(ConfigError, match="tls"):
            ZenohSettings(connect=(ep,), security=creds, user="viewer")
    ZenohSettings(connect=("tls/192.0.2.2:7447", "unixsock-stream//tmp/h.sock"), security=creds, user="viewer")
    with pytest.raises(ConfigError, match="credentials"):
        ZenohSettings(connect=("tls/localhost:7447",), security=None)
    for path in ("access_control/enabled", "transport/auth/usrpwd/user", "transport/link/tls", "transport",
                 "/Access_Control"):
        with pytest.raises(ConfigError, match="security"):
            make_config(ZenohSettings(security=creds, user="viewer", extra=((path, "false"),)))


def test_listening_peer_enforces_the_policy(creds: security.Security, wait_until: Callable[..., Any]) -> None:
    """A peer that others connect to directly (a control-path shortcut) admits and filters as the router does."""
    ep = f"tcp/127.0.0.1:{free_loopback_port()}"
    listener = ZenohSettings(mode="peer", connect=(), listen=(ep,), security=creds, user="motor_bridge")
    with Service("motor_bridge", listener) as bridge:
        commands = bridge.fifo(t.JOINT_COMMAND)
        peer = ZenohSettings(mode="peer", connect=(ep,), security=creds)
        with Service("controller", peer) as ctl, Service("viewer", peer) as viewer:
            pub = ctl.publisher(t.JOINT_COMMAND)
            forged = viewer.publisher(t.JOINT_COMMAND)
            wait_until(pub.has_subscribers, timeout=10.0, what="the bridge's subscription")
            for i in range(3):
                forged.put(replace(example(m.JointCommand), seq=100 + i))
                pub.put(replace(example(m.JointCommand), seq=i))
            wait_until(lambda: commands.qsize() >= 3, timeout=10.0, what="the commands")
            assert {s.service for s in query_status(viewer.session, timeout=2.0)} >= {"motor_bridge"}
            assert [commands.get_nowait().seq for _ in range(commands.qsize())] == [0, 1, 2]
        with pytest.raises(HopperError):
            open_session(ZenohSettings(mode="client", connect=(ep,), security=None))


def test_tls_on_loopback_with_the_deployment_ca(creds: security.Security, wait_until: Callable[..., Any]) -> None:
    """The two-machine layout on loopback: the router listens on tcp for the control path and on tls for the
    laptop; the controller (the laptop side here) connects over tls, the bridge over tcp."""
    port, tcp_port = free_loopback_port(), free_loopback_port()
    tls_ep, tcp_ep = f"tls/localhost:{port}", f"tcp/127.0.0.1:{tcp_port}"
    router = ZenohSettings(mode="router", connect=(), listen=(tcp_ep, tls_ep), security=creds, user="router")
    # as in a compose container: a folder with only the service's own password and the CA
    own = creds.dir.parent / f"controller-only-{time.monotonic_ns()}"
    own.mkdir(mode=0o700)
    for f in ("controller.password", "ca.pem"):
        (own / f).write_bytes((creds.dir / f).read_bytes())
        os.chmod(own / f, 0o600)
    with Service("router", router):
        client = ZenohSettings(connect=(tls_ep,), security=security.Security(own))
        local = ZenohSettings(connect=(tcp_ep,), security=creds)
        with Service("controller", client) as ctl, Service("motor_bridge", local) as bridge:
            commands = bridge.fifo(t.JOINT_COMMAND)
            pub = ctl.publisher(t.JOINT_COMMAND)
            wait_until(pub.has_subscribers, timeout=10.0, what="the bridge's subscription")
            pub.put(replace(example(m.JointCommand), seq=7))
            assert commands.get(timeout=10.0).seq == 7
        with pytest.raises(HopperError, match="missing"):  # the folder holds no other role's password
            open_session(client, "motor_bridge")
        with pytest.raises(HopperError):  # plain TCP to the TLS port
            open_session(ZenohSettings(connect=(f"tcp/127.0.0.1:{port}",), security=creds), "controller")
        other = security.init(creds.dir.parent / f"other-{time.monotonic_ns()}")  # the right password, but
        (other.dir / "controller.password").write_bytes((own / "controller.password").read_bytes())  # the CA
        with pytest.raises(HopperError):                                          # of another deployment
            open_session(ZenohSettings(connect=(tls_ep,), security=other), "controller")


def test_hopper_run_picks_its_credentials(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """--insecure, --security-dir, $HOPPER_SECURITY_DIR, the deployment's folder if it holds credentials, else
    ephemeral ones in a private temp folder."""
    from hopper_cli import run as run_cmd

    monkeypatch.delenv(security.ENV_DIR, raising=False)
    monkeypatch.setattr(security, "DEFAULT_DIR", tmp_path / "nothing-here")
    cleanups: list[Any] = []
    monkeypatch.setattr(run_cmd.atexit, "register", lambda f, *a: cleanups.append((f, a)))

    def pick(**kw: Any) -> tuple[security.Security | None, str]:
        return run_cmd._security(argparse.Namespace(**({"insecure": False, "security_dir": None} | kw)))

    assert pick(insecure=True) == (None, "open bus (--insecure)")
    given = security.init(tmp_path / "given")
    assert pick(security_dir=given.dir)[0] == given
    monkeypatch.setenv(security.ENV_DIR, str(given.dir))
    assert pick()[0] == given
    monkeypatch.delenv(security.ENV_DIR)
    sec, note = pick()
    assert note == "ephemeral credentials" and sec is not None and sec.password("controller")
    tmp = sec.dir.parent
    assert stat.S_IMODE(tmp.stat().st_mode) == 0o700 and REPO not in tmp.parents
    (f, a), = cleanups
    f(*a)  # what runs when hopper run exits
    assert not tmp.exists()
