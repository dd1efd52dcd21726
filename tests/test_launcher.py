"""`tta up`: real router + real `tta run relay` children, supervised (deploy/launcher.py)."""
from __future__ import annotations

import os
import signal
import time

import psutil
import pytest
from conftest import Proc, free_port, status_of, wait_for

from common.config import LaunchSettings
from deploy.graph import NODES, Node
from deploy.launcher import missing_services, next_backoff


def launcher_status(session, timeout: float = 1.0) -> dict | None:
    return status_of(session, "launcher", timeout=timeout)


@pytest.fixture
def up(tmp_path):
    """`tta up --services relay` on a free port; yields (proc, session, log_dir)."""
    from common.bus import open_session
    from common.config import ZenohSettings

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    # the back-off resets after a child was up stable_after_s: a restart slower than the default 10 s on a
    # loaded machine would reset it between the two kills of the back-off test
    cfg = tmp_path / "tta.toml"
    cfg.write_text("[launch]\nstable_after_s = 120\n")
    proc = Proc(["up", "--services", "relay", "--connect", endpoint, "--log-dir", str(tmp_path / "logs")],
                env={"TTA_CONFIG": str(cfg)})
    assert proc.wait_log("tta up: ready", 40), proc.log()
    session = open_session(ZenohSettings(mode="peer", connect=[endpoint]))
    children = psutil.Process(proc.pid).children(recursive=True)
    yield proc, session, tmp_path / "logs"
    session.close()
    if proc.alive():
        proc.stop(signal.SIGINT, timeout=15)
    children += [c for c in psutil.process_iter() if c.pid not in {x.pid for x in children}
                 and any(f"127.0.0.1:{endpoint.rsplit(':', 1)[1]}" in a for a in _cmdline(c))]
    _, left = psutil.wait_procs(children, timeout=5)
    for c in left:
        c.kill()
    assert not left, f"processes outlived the launcher: {[(c.pid, _cmdline(c)) for c in left]}"


def _cmdline(p: psutil.Process) -> list[str]:
    try:
        return p.cmdline()
    except psutil.Error:
        return []


def test_backoff_doubles_from_initial_up_to_the_cap():
    s = LaunchSettings(backoff_initial_s=0.5, backoff_max_s=4.0)
    seq, b = [], s.backoff_initial_s
    for _ in range(6):
        seq.append(b)
        b = next_backoff(b, s)
    assert seq == [0.5, 1.0, 2.0, 4.0, 4.0, 4.0]


def test_services_without_a_node_module_are_reported_missing(monkeypatch):
    monkeypatch.setitem(NODES, "not_built", Node("services.not_built_yet.node", (), ()))
    got = missing_services(["relay", "not_built", "no_such_service"])
    assert set(got) == {"not_built", "no_such_service"}
    assert "services.not_built_yet.node is missing" in got["not_built"]
    assert "unknown service" in got["no_such_service"]


def test_killed_child_is_restarted_with_backoff_and_counted(up):
    proc, session, _ = up
    st = wait_for(lambda: (s := launcher_status(session)) and s["children"]["relay"]["live_token"] and s, 15)
    assert st, proc.log()
    old_pid = st["children"]["relay"]["pid"]
    os.kill(old_pid, signal.SIGKILL)
    t_kill = time.monotonic()
    st = wait_for(lambda: (s := launcher_status(session)) and s["children"]["relay"]["restarts"] == 1
                  and s["children"]["relay"]["live_token"] and s, 20, interval=0.1)
    assert st, proc.log()
    relay = st["children"]["relay"]
    assert relay["pid"] != old_pid and psutil.pid_exists(relay["pid"])
    assert relay["exit_codes"] == [-signal.SIGKILL]
    assert st["restarts"] == 1
    # second kill: the back-off has doubled (0.5 s -> 1.0 s), so the restart takes at least 1 s
    os.kill(relay["pid"], signal.SIGKILL)
    t_kill = time.monotonic()
    st = wait_for(lambda: (s := launcher_status(session)) and s["children"]["relay"]["restarts"] == 2
                  and s["children"]["relay"]["alive"] and s, 20, interval=0.05)
    assert st and time.monotonic() - t_kill >= 1.0, proc.log()
    log = proc.log()
    assert "restart service=relay exit=-9" in log and "backoff_s=1.00" in log
    assert "Traceback" not in log


def test_ctrl_c_stops_every_child_within_seconds_leaving_no_orphans(up):
    proc, session, log_dir = up
    children = psutil.Process(proc.pid).children(recursive=True)
    names = {" ".join(c.cmdline()[3:5]) for c in children}
    assert {"run relay", "router --log-level"} <= names, names
    dt = proc.stop(signal.SIGINT, timeout=15)
    assert dt < 6.0, f"tta up took {dt:.1f}s to stop"
    assert proc.p.returncode == 0, proc.log()
    gone, alive = psutil.wait_procs(children, timeout=1)
    assert not alive, f"orphans left: {[c.pid for c in alive]}"
    assert "shutdown_done" in proc.log()
    assert "stopped service=relay" in (log_dir / "relay.log").read_text()


def test_children_die_with_a_sigkilled_launcher(up):
    proc, session, _ = up
    children = psutil.Process(proc.pid).children(recursive=True)
    assert len(children) >= 2
    proc.p.kill()
    proc.p.wait()
    gone, alive = psutil.wait_procs(children, timeout=5)
    assert not alive, f"orphans after SIGKILL of the launcher: {[c.pid for c in alive]}"


def test_launcher_starts_the_config_s_services_or_the_whole_pipeline(monkeypatch):
    from common.config import TtaConfig
    from deploy.graph import PIPELINE
    from deploy.launcher import Launcher

    chosen = Launcher(TtaConfig.model_validate({"launch": {"services": ["relay"]}}))
    assert chosen.requested == ["relay"] and chosen.services == ["relay"]
    everything = Launcher(TtaConfig())
    assert everything.requested == list(PIPELINE)
    assert set(everything.services) | set(everything.missing) == set(PIPELINE)
    argv = chosen.service_argv("relay")
    assert argv[1:5] == ["-m", "deploy.cli", "run", "relay"] and "--connect" in argv


def test_a_wildcard_status_query_gets_one_reply_per_service(up):
    """Each status reply carries its own key, so `tta status` (status/*) sees every service."""
    from common.keys import Keys
    from deploy.cmd_status import query_status

    proc, session, _ = up
    names, status = query_status(session, Keys("r1"), timeout=5.0)
    assert {"relay", "launcher"} <= set(status), (names, sorted(status))
    assert status["relay"]["service"] == "relay" and "restarts" in status["launcher"]
