"""What bus security costs on the control path (prints figures; not a test).

Run: ``.venv/bin/python bench/security.py [--count 3000] [--rounds 2]``

A JointState -> JointCommand round trip (the bridge -> controller -> bridge path, the encoded messages
as payloads, REAL_TIME + express + BLOCK as the registry has them) through a router in its own
process, in four set-ups, interleaved round by round so that the load of this shared machine hits
them alike:

- ``plain``: an open bus (tcp, no login, no access control), the baseline;
- ``usrpwd``: what ``hopper run`` ships: tcp, each session logged in as its role, the router's
  default-deny policy generated from the topic registry;
- ``tls``: the same over ``tls/localhost`` (the between-machines link);
- ``mtls``: mutual TLS, each session with its own certificate, the same policy keyed by the
  certificates' common names (the alternative to passwords).

Everything stays on 127.0.0.1; every loop is bounded in count and time.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import zenoh

from shared import messages as m
from shared import security
from shared import topics as t
from shared.stats import percentiles
from shared.zenoh_config import ZenohSettings, config_dict, free_loopback_port, open_config

MODES = ("plain", "usrpwd", "tls", "mtls")


def _client_cert(sec: security.Security, cn: str) -> tuple[Path, Path]:
    """A client certificate for ``cn`` signed by the deployment's CA (mTLS only; hopper ships passwords)."""
    import datetime

    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import NameOID

    ca_key = serialization.load_pem_private_key((sec.dir / "ca.key").read_bytes(), None)
    ca = x509.load_pem_x509_certificate(sec.ca.read_bytes())
    key = ec.generate_private_key(ec.SECP256R1())
    now = datetime.datetime.now(datetime.UTC)
    cert = (x509.CertificateBuilder().subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, cn)]))
            .issuer_name(ca.subject).public_key(key.public_key()).serial_number(x509.random_serial_number())
            .not_valid_before(now - datetime.timedelta(minutes=5)).not_valid_after(now + datetime.timedelta(days=1))
            .add_extension(x509.SubjectAlternativeName([x509.DNSName(cn)]), critical=False)
            .sign(ca_key, hashes.SHA256()))  # type: ignore[arg-type]
    kp, cp = sec.dir / f"{cn}.key", sec.dir / f"{cn}.crt"
    kp.write_bytes(key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                                     serialization.NoEncryption()))
    cp.write_bytes(cert.public_bytes(serialization.Encoding.PEM))
    return kp, cp


def configs(mode: str, sec: security.Security) -> dict[str, dict[str, Any]]:
    """zenoh configs (JSON) of the router, the pinger (motor_bridge) and the ponger (controller)."""
    port = free_loopback_port()
    ep = f"{'tcp/127.0.0.1' if mode in ('plain', 'usrpwd') else 'tls/localhost'}:{port}"
    s = None if mode == "plain" else sec
    router = config_dict(ZenohSettings(mode="router", connect=(), listen=(ep,), security=s, user="router"))
    out = {"router": router}
    for role in ("motor_bridge", "controller"):
        out[role] = config_dict(ZenohSettings(connect=(ep,), security=s, user=role))
    if mode == "mtls":  # certificates instead of passwords: the same policy, subjects by common name
        acl = router["access_control"]
        acl["subjects"] = [{"id": sub["id"], "cert_common_names": sub["usernames"]} for sub in acl["subjects"]]
        del router["transport"]["auth"]
        router["transport"]["link"]["tls"]["enable_mtls"] = True
        for role in ("motor_bridge", "controller"):
            kp, cp = _client_cert(sec, role)
            del out[role]["transport"]["auth"]
            out[role]["transport"]["link"]["tls"] |= {"enable_mtls": True, "connect_private_key": str(kp),
                                                      "connect_certificate": str(cp)}
    return out


def _open(cfg: dict[str, Any]) -> zenoh.Session:
    return open_config(cfg)


def _pub(s: zenoh.Session, topic: t.Topic) -> zenoh.Publisher:
    return s.declare_publisher(topic.key(), congestion_control=zenoh.CongestionControl.BLOCK,
                               priority=zenoh.Priority.REAL_TIME, express=True)


def pong(cfg: dict[str, Any]) -> None:
    """The controller's side: answer every JointState with a JointCommand, for at most 120 s."""
    with _open(cfg) as s:
        pub = _pub(s, t.JOINT_COMMAND)
        zero = m.JointTarget(0.0, 0.0, 0.0, 0.0, 0.0)
        answer = m.encode(m.JointCommand(1, 0, zero, zero, "staging", 0, 0))
        s.declare_subscriber(t.JOINT_STATE.key(), lambda smp: pub.put(answer))
        time.sleep(120.0)  # the parent terminates this child when done


def _child(role: str, cfg: dict[str, Any]) -> subprocess.Popen[bytes]:
    return subprocess.Popen([sys.executable, __file__, "--role", role, "--config", json.dumps(cfg)],
                            stdin=subprocess.DEVNULL)


def rtt(cfgs: dict[str, dict[str, Any]], count: int, warmup: int) -> list[int]:
    router = _child("router", cfgs["router"])
    procs = [router]
    try:
        deadline = time.monotonic() + 30.0
        while True:
            try:
                s = _open(cfgs["motor_bridge"])
                break
            except zenoh.ZError:
                if time.monotonic() > deadline or router.poll() is not None:
                    raise SystemExit("the router did not come up") from None
                time.sleep(0.05)
        procs.append(_child("pong", cfgs["controller"]))
        with s:
            sub = s.declare_subscriber(t.JOINT_COMMAND.key(), zenoh.handlers.FifoChannel(16))
            pub = _pub(s, t.JOINT_STATE)
            payload = m.encode(m.JointState(time.monotonic_ns(), 0, 0.1, 0.2, 0.3, -0.4, 0.5, 0.6, 0.26, 0.01,
                                            0.0, 0.0, 10, 10, 0, 0))
            while True:  # until the pong's subscription and the answer path are routed
                pub.put(payload)
                if sub.try_recv() is not None:
                    break
                if time.monotonic() > deadline:
                    raise SystemExit("no answer through the router (access control?)")
                time.sleep(0.05)
            while sub.try_recv() is not None:
                pass
            out = []
            for i in range(count + warmup):
                t0 = time.perf_counter_ns()
                pub.put(payload)
                sub.recv()
                if i >= warmup:
                    out.append(time.perf_counter_ns() - t0)
            return out
    finally:
        for p in reversed(procs):
            p.terminate()
            p.wait(10.0)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--role", choices=["main", "router", "pong"], default="main", help=argparse.SUPPRESS)
    p.add_argument("--config", default="", help=argparse.SUPPRESS)
    p.add_argument("--count", type=int, default=3000, help="round trips per set-up and round (default %(default)s)")
    p.add_argument("--warmup", type=int, default=200, help="round trips not counted (default %(default)s)")
    p.add_argument("--rounds", type=int, default=2, help="interleaved rounds (default %(default)s)")
    args = p.parse_args()
    if args.role == "router":
        with _open(json.loads(args.config)):
            time.sleep(300.0)  # the parent terminates this child when done
        return 0
    if args.role == "pong":
        pong(json.loads(args.config))
        return 0
    with tempfile.TemporaryDirectory(prefix="hopper-bench-security-") as tmp:
        sec = security.init(Path(tmp) / "bus")
        samples: dict[str, list[int]] = {mode: [] for mode in MODES}
        for r in range(args.rounds):
            for mode in MODES if r % 2 == 0 else reversed(MODES):
                samples[mode] += rtt(configs(mode, sec), args.count, args.warmup)
    base = percentiles(samples["plain"], (0.5, 0.99))
    print(f"control-path round trip (JointState -> controller -> JointCommand) through a router process, "
          f"{args.rounds} x {args.count} each, interleaved:")
    for mode in MODES:
        p50, p99 = percentiles(samples[mode], (0.5, 0.99))
        print(f"  {mode:7s} p50 {p50 / 1e3:6.1f} us  p99 {p99 / 1e3:7.1f} us   "
              f"x{p50 / base[0]:.2f} / x{p99 / base[1]:.2f} of plain")
    return 0


if __name__ == "__main__":
    sys.exit(main())
