"""Deployment files: docker-compose + Dockerfile reference only what exists, every Zenoh config loads,
`tta certs` makes a usable CA/key pairs, and the TLS + access-control router really enforces the
policy on loopback (a real `tta router`, a real `tta run relay` as a vehicle client)."""
from __future__ import annotations

import argparse
import importlib
import json
import re
import signal
import stat
import time

import pytest
import zenoh
from conftest import ROOT, Proc, free_port, wait_for

from common.options import coerce_strings
from deploy.cli import VERBS, build_parser
from deploy.cmd_run import parse_options
from deploy.graph import NODES, PIPELINE
from deploy.service_options import options_model, validate

yaml = pytest.importorskip("yaml", reason="PyYAML (dev dependency) is needed to parse docker-compose.yml")

COMPOSE = ROOT / "docker-compose.yml"
ZENOH = ROOT / "deploy" / "zenoh"
IN_IMAGE = "/opt/tta/"  # WORKDIR of deploy/Dockerfile


@pytest.fixture(scope="module")
def compose() -> dict:
    return yaml.safe_load(COMPOSE.read_text())


@pytest.fixture(scope="module")
def certs(tmp_path_factory):
    from deploy.cmd_certs import main

    out = tmp_path_factory.mktemp("deploy") / "certs"
    assert main(argparse.Namespace(out=str(out), subjects="router,vehicle,viewer", san=["10.77.0.1", "tta-router"],
                                   days=2)) == 0
    return out


def _parse_tta_command(argv: list[str]) -> argparse.Namespace:
    """Parse a container command exactly as `tta` would (fails on a wrong verb, option or service)."""
    verb = argv[0]
    assert verb in VERBS, f"compose runs unknown verb {verb!r}"
    module = importlib.import_module(VERBS[verb][0])
    p = build_parser(verb, module, argv[1:])
    p.exit_on_error = False
    args = p.parse_args(argv[1:])
    if verb == "run":  # the options are the service's (unknown key or bad value: OptionsError)
        model = options_model(args.service)
        validate(args.service, [("--opt", coerce_strings(model, parse_options(args.opt)))], model)
    return args


def test_compose_runs_the_six_services_in_client_mode_with_health_checks(compose):
    services = compose["services"]
    tta = {n: s for n, s in services.items() if s.get("image", "").startswith("tta")}
    run = {_parse_tta_command(s["command"]).service: n for n, s in tta.items()
           if s["command"][0] == "run" and not s.get("profiles")}  # profiles: optional extras (ros2_bridge)
    assert set(run) == set(PIPELINE), f"compose runs {sorted(run)}, the pipeline is {sorted(PIPELINE)}"
    for name in PIPELINE:
        s = tta[run[name]]
        assert s["environment"]["TTA_MODE"] == "client"
        assert s["environment"]["TTA_CONNECT"].endswith("router:7447")
        assert s.get("ipc") == "host", f"{name}: same-host shared memory needs ipc: host"
        hc = " ".join(s["healthcheck"]["test"])
        assert "tta status" in hc and name in hc, f"{name}: health check {hc!r}"
        assert "router" in s["depends_on"]
    assert services["router"]["image"].startswith("eclipse/zenoh")
    assert "replay" in services["replay"]["profiles"]
    assert _parse_tta_command(services["replay"]["command"]).recording.endswith(".mcap")
    assert _parse_tta_command(services["record"]["command"]).out.endswith(".mcap")
    map_volumes = [v.split(":")[1] for v in tta[run["map_keeper"]]["volumes"]]
    assert "/var/lib/tta/map" in map_volumes
    assert any("calibration" in v for s in tta.values() for v in s.get("volumes", []))


def test_compose_references_only_files_and_volumes_that_exist(compose):
    declared = set(compose.get("volumes") or {})
    mounted: dict[str, str] = {}  # container path -> host path
    for name, s in compose["services"].items():
        for v in s.get("volumes", []):
            src, dst = v.split(":")[:2]
            if src.startswith("."):
                assert (ROOT / src).exists(), f"{name}: bind mount {src} does not exist"
                mounted[dst] = src
            else:
                assert src in declared, f"{name}: named volume {src} is not declared"
        for cfg_file in re.findall(r"-c\s+(\S+)|\"-c\", \"([^\"]+)\"", json.dumps(s.get("command", []))):
            path = next(p for p in cfg_file if p)
            assert path in mounted, f"{name}: {path} is not mounted"
    for name, s in compose["services"].items():
        for var in ("TTA_CONFIG", "TTA_ZENOH_CONFIG"):
            path = (s.get("environment") or {}).get(var)
            if path:
                host = next((ROOT / src / path[len(dst):].lstrip("/") if path != dst else ROOT / src
                             for dst, src in mounted.items() if path == dst or path.startswith(dst + "/")), None)
                assert host is not None and host.exists(), f"{name}: {var}={path} maps to no existing file"
    for node in NODES.values():
        assert node.module.startswith("services.")


def test_dockerfile_is_one_image_with_tta_as_entry_point():
    text = (ROOT / "deploy" / "Dockerfile").read_text()
    assert 'ENTRYPOINT ["tta"]' in text
    assert "libusb-1.0-0" in text and "pip install" in text
    for src in re.findall(r"^COPY (\S+)", text, re.M):
        assert (ROOT / src).exists(), f"Dockerfile copies {src} which does not exist"
    assert f"WORKDIR {IN_IMAGE.rstrip('/')}" in text
    assert "python -m deploy.warm_kernels" in text  # the image starts warm


def test_warm_kernels_compiles_or_loads_every_services_kernels(capsys):
    from deploy.warm_kernels import WARM, main

    assert main() == 0
    out = capsys.readouterr().out
    assert [line.split()[1] for line in out.splitlines()[:-1]] == [f"service={name}" for name, _ in WARM]
    assert {name for name, _ in WARM} == {"camera_calibration", "lidar_odometry", "fusion", "map_keeper",
                                          "grid_publisher", "path_scorer"}


def test_example_config_loads():
    from common.config import load_config

    cfg = load_config(ROOT / "deploy" / "tta.toml", env={})
    assert cfg.launch.router and cfg.robot_profile.mass_kg == 250.0


def test_certs_have_subject_cn_and_sans_signed_by_the_ca(certs):
    from cryptography import x509
    from cryptography.hazmat.primitives.asymmetric import ec

    ca = x509.load_pem_x509_certificate((certs / "ca.pem").read_bytes())
    for subject in ("router", "vehicle", "viewer"):
        cert = x509.load_pem_x509_certificate((certs / f"{subject}.pem").read_bytes())
        assert cert.subject.get_attributes_for_oid(x509.NameOID.COMMON_NAME)[0].value == subject
        san = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
        assert {"localhost", "tta-router"} <= set(san.get_values_for_type(x509.DNSName))
        assert {"127.0.0.1", "10.77.0.1"} <= {str(a) for a in san.get_values_for_type(x509.IPAddress)}
        ca.public_key().verify(cert.signature, cert.tbs_certificate_bytes, ec.ECDSA(cert.signature_hash_algorithm))
        assert stat.S_IMODE((certs / f"{subject}.key").stat().st_mode) == 0o600
    users = dict(line.split(":", 1) for line in (certs / "usrpwd.txt").read_text().split())
    assert set(users) == {"vehicle", "viewer"} and all(len(p) >= 20 for p in users.values())


def test_every_zenoh_config_loads(certs):
    committed = sorted(ZENOH.glob("*.json5"))
    assert {p.name for p in committed} >= {"router.json5", "vehicle.json5", "viewer.json5", "router-tls.json5",
                                           "vehicle-tls.json5", "viewer-tls.json5"}
    rendered = sorted((certs / "zenoh").glob("*.json5"))
    assert len(rendered) == 3
    for path in committed + rendered:
        cfg = zenoh.Config.from_file(str(path))
        assert json.loads(cfg.get_json("mode")) in ("router", "client"), path
    for path in rendered:
        text = path.read_text()
        assert "written-by-tta-certs" not in text and '"certs/' not in text
        tls = json.loads(zenoh.Config.from_file(str(path)).get_json("transport/link/tls"))
        for k, v in tls.items():
            if k.endswith(("certificate", "private_key")) and v:
                assert (certs / v.rsplit("/", 1)[-1]).exists() and v.startswith(str(certs.resolve())), (path, k, v)


def _client(config: str, endpoint: str, timeout_ms: int = 3000):
    from common.bus import zenoh_config
    from common.config import ZenohSettings

    cfg = zenoh_config(ZenohSettings(mode="client", connect=[endpoint], config_file=config))
    cfg.insert_json5("connect/timeout_ms", str(timeout_ms))
    return zenoh.open(cfg)


def test_tls_router_lets_the_viewer_query_status_but_drops_its_sensor_put(certs, tmp_path):
    z = certs / "zenoh"
    endpoint = f"tls/127.0.0.1:{free_port()}"
    router = Proc(["router", "--zenoh-config", str(z / "router-tls.json5"), "--listen", endpoint])
    relay = None
    sessions = []
    try:
        assert router.wait_log("router listening", 20), router.log()
        relay = Proc(["run", "relay", "--mode", "client", "--connect", endpoint, "--zenoh-config", str(z / "vehicle-tls.json5"),
                      "--opt", "input=tta/r1/lidar/scan", "--opt", "output=tta/r1/relay/out"])
        vehicle = _client(str(z / "vehicle-tls.json5"), endpoint)
        viewer = _client(str(z / "viewer-tls.json5"), endpoint)
        sessions += [vehicle, viewer]

        def status(session, key="tta/r1/status/relay"):
            for r in session.get(key, timeout=1.0):
                if r.ok is not None:
                    return json.loads(r.ok.payload.to_bytes())
            return None

        assert wait_for(lambda: status(vehicle), 20), relay.log()
        from test_runtime import scan

        from common.codec import encode

        viewer.put("tta/r1/lidar/scan", encode(scan(0)))  # denied at the router
        time.sleep(0.5)
        vehicle.put("tta/r1/lidar/scan", encode(scan(1)))  # allowed
        st = wait_for(lambda: (s := status(viewer)) and s["processed"] >= 1 and s, 10)
        assert st, "the viewer could not query the relay's status over TLS"
        time.sleep(0.5)
        st = status(viewer)
        assert st["received"] == 1 and st["processed"] == 1, f"the viewer's put reached the pipeline: {st}"
        assert status(viewer, "tta/r1/relay/out") is None  # not a status key: query denied, no reply
        with pytest.raises(zenoh.ZError):
            bad = (tmp_path / "badpw.json5")
            bad.write_text(re.sub(r'password: "[^"]+"', 'password: "wrong"', (z / "viewer-tls.json5").read_text()))
            sessions.append(_client(str(bad), endpoint, 1500))
    finally:
        for s in sessions:
            s.close()
        for p in (relay, router):
            if p is not None:
                p.stop(signal.SIGTERM)
    assert "Traceback" not in relay.log()


def test_client_with_a_certificate_from_another_ca_cannot_join(certs, tmp_path):
    from deploy.cmd_certs import make_certs, make_passwords, render_config

    other = tmp_path / "other"
    make_certs(other, ["viewer"])
    # the right CA to check the router and the right password, but a certificate the router's CA never signed
    text = render_config(ZENOH / "viewer-tls.json5", other, make_passwords(tmp_path, ["viewer"]))
    text = text.replace(str((other / "ca.pem").resolve()), str((certs / "ca.pem").resolve()))
    users = dict(line.split(":", 1) for line in (certs / "usrpwd.txt").read_text().split())
    text = re.sub(r'password: "[^"]+"', f'password: "{users["viewer"]}"', text)
    (tmp_path / "wrongcert.json5").write_text(text)
    endpoint = f"tls/127.0.0.1:{free_port()}"
    router = Proc(["router", "--zenoh-config", str(certs / "zenoh" / "router-tls.json5"), "--listen", endpoint])
    try:
        assert router.wait_log("router listening", 20), router.log()
        _client(str(certs / "zenoh" / "viewer-tls.json5"), endpoint).close()  # the genuine one joins
        with pytest.raises(zenoh.ZError):
            _client(str(tmp_path / "wrongcert.json5"), endpoint, 1500)
    finally:
        router.stop()
