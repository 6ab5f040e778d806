"""The deploy files, checked by the tools that will read them on the breaker PC."""

from __future__ import annotations

import json
import re
import subprocess
import sys
import tomllib
from pathlib import Path

from edge.cli import main
from edge.config import load_config
from edge.metrics import Metrics

ROOT = Path(__file__).resolve().parent.parent
DEPLOY = ROOT / "deploy"
UNIT = DEPLOY / "rockbreaker-edge.service"
INSTALLED_EDGE = "/opt/rockbreaker/venv/bin/edge"


def _run(*args: str, **kwargs) -> subprocess.CompletedProcess:
    return subprocess.run(list(args), capture_output=True, text=True, check=False, **kwargs)


def test_unit_passes_systemd_analyze_verify_silently(tmp_path: Path) -> None:
    # verify also checks that ExecStart exists: point it at the `edge` of the environment
    # running the tests (install.sh puts it at /opt/rockbreaker/venv/bin/edge); the
    # checkout need not hold that environment (a worktree, a clone using another's).
    text = UNIT.read_text()
    assert f"ExecStart={INSTALLED_EDGE} run --config /etc/rockbreaker/service.toml" in text
    local = tmp_path / UNIT.name
    local.write_text(text.replace(INSTALLED_EDGE, str(Path(sys.executable).parent / "edge")))
    result = _run("systemd-analyze", "verify", str(local))
    assert result.returncode == 0, result.stderr
    assert result.stdout == "" and result.stderr == ""


def test_unit_exposure_is_at_most_four() -> None:
    result = _run("systemd-analyze", "security", "--offline=yes", str(UNIT))
    match = re.search(r"Overall exposure level for \S+: (\d+\.\d+)", result.stdout)
    assert match, result.stdout + result.stderr
    assert float(match.group(1)) <= 4.0


def test_unit_is_a_notify_service_with_watchdog_and_sandbox() -> None:
    lines = set(UNIT.read_text().splitlines())
    for required in ("Type=notify", "Restart=on-failure", "ProtectSystem=strict",
                     "StateDirectory=rockbreaker", "ConfigurationDirectory=rockbreaker"):
        assert required in lines
    assert any(line.startswith("WatchdogSec=") for line in lines)
    families = next(line for line in lines if line.startswith("RestrictAddressFamilies="))
    assert "AF_CAN" in families.split("=", 1)[1].split()


def test_a_bad_config_exits_2_and_the_unit_does_not_restart_on_it(tmp_path: Path) -> None:
    assert "RestartPreventExitStatus=2" in UNIT.read_text().splitlines()
    bad = tmp_path / "service.toml"
    bad.write_text("[can]\ncontroller_timeout_s = inf\n")
    assert main(["run", "--config", str(bad), "--duration", "1"]) == 2


def test_alert_rules_pass_promtool() -> None:
    result = _run("promtool", "check", "rules", str(DEPLOY / "prometheus/alerts.yml"))
    assert result.returncode == 0, result.stdout + result.stderr
    assert "SUCCESS: 8 rules found" in result.stdout


def _exported_names() -> set[str]:
    from prometheus_client import generate_latest

    metrics = Metrics(["left"], ["perception"])
    text = generate_latest(metrics.registry).decode()
    names = set(re.findall(r"^(rockbreaker_\w+)", text, flags=re.M))
    # scraped from the boom link's stats at run time (see BoomLinkCollector)
    return names | {"rockbreaker_can_errors_total", "rockbreaker_can_rx_rejects_total",
                    "rockbreaker_controller_timeouts_total", "rockbreaker_can_frames_sent_total",
                    "rockbreaker_plans_refused_total", "rockbreaker_targets_sent_total",
                    "rockbreaker_plans_sent_total", "rockbreaker_controller_alive",
                    "rockbreaker_can_link_fault"}


def test_alerts_and_dashboard_use_only_metrics_the_service_exports() -> None:
    exported = _exported_names()
    alerts = (DEPLOY / "prometheus/alerts.yml").read_text()
    dashboard = json.loads((DEPLOY / "grafana/rockbreaker.json").read_text())
    exprs = [target["expr"] for panel in dashboard["panels"] for target in panel["targets"]]
    used = set(re.findall(r"rockbreaker_\w+", alerts + "\n".join(exprs)))
    assert used and used <= exported, sorted(used - exported)


def test_dashboard_panels_have_unique_ids_and_a_uid() -> None:
    dashboard = json.loads((DEPLOY / "grafana/rockbreaker.json").read_text())
    ids = [panel["id"] for panel in dashboard["panels"]]
    assert dashboard["uid"] == "rockbreaker-edge"
    assert len(ids) == len(set(ids))


def test_production_config_validates_with_two_blazes_and_socketcan() -> None:
    config = load_config(DEPLOY / "service.toml")
    assert {s.driver for s in config.sensors.values()} == {"blaze"}
    assert len({s.serial for s in config.sensors.values()}) == 2
    assert config.can.interface == "socketcan" and config.can.channel == "can0"
    assert not config.boom_sim.enabled
    assert config.calibration.file.startswith("/etc/rockbreaker/")
    assert config.metrics.host == "127.0.0.1"


def test_install_script_is_valid_bash() -> None:
    result = _run("bash", "-n", str(DEPLOY / "install.sh"))
    assert result.returncode == 0, result.stderr


def test_staged_install_lays_out_opt_and_etc_and_is_idempotent(tmp_path: Path) -> None:
    args = ["bash", str(DEPLOY / "install.sh"), "--root", str(tmp_path), "--no-venv",
            "--gige-iface", "enp3s0"]
    first = _run(*args)
    assert first.returncode == 0, first.stderr
    site = tmp_path / "etc/rockbreaker/service.toml"
    site.write_text(site.read_text() + "\n# site edit\n")
    snapshot = {p: p.read_bytes() for p in tmp_path.rglob("*") if p.is_file()}
    second = _run(*args)
    assert second.returncode == 0, second.stderr
    assert {p: p.read_bytes() for p in tmp_path.rglob("*") if p.is_file()} == snapshot
    assert site.read_text().endswith("# site edit\n")
    gige = (tmp_path / "etc/systemd/network/60-rockbreaker-gige-enp3s0.network").read_text()
    assert "MTUBytes=9000" in gige
    sysctl = (tmp_path / "etc/sysctl.d/60-rockbreaker-gige.conf").read_text()
    assert "net.core.rmem_max" in sysctl
    assert (tmp_path / "etc/systemd/system/rockbreaker-edge.service").read_text() == \
        UNIT.read_text()
    assert (tmp_path / "etc/systemd/network/can0.network").read_text() == \
        (DEPLOY / "can0.network").read_text()
    rule = tmp_path / "etc/udev/rules.d/80-can0-txqueuelen.rules"
    assert rule.read_text() == (DEPLOY / "network/80-can0-txqueuelen.rules").read_text()


def test_install_script_rejects_an_unknown_option() -> None:
    result = _run("bash", str(DEPLOY / "install.sh"), "--frobnicate")
    assert result.returncode == 2
    assert "unknown option --frobnicate" in result.stderr


def test_the_lock_pins_every_run_time_dependency_as_installed_with_its_hash() -> None:
    check = _run(sys.executable, str(DEPLOY / "lock.py"), "--check")
    assert check.returncode == 0, check.stderr
    text = (DEPLOY / "requirements.lock").read_text()
    entries = re.findall(r"^(\S+)==(\S+) \\\n    --hash=sha256:([0-9a-f]{64})$", text, re.M)
    assert len(entries) == text.count("==") > 20
    names = {name for name, _, _ in entries}
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    for requirement in project["dependencies"]:
        assert re.split(r"[<>=!~\[ ;]", requirement)[0].lower() in names, requirement
    assert "setuptools" in names  # the build backend: the service is built offline


def test_install_fetches_only_hashed_pins_and_warms_up_the_installed_package() -> None:
    script = (DEPLOY / "install.sh").read_text().replace("\\\n", " ")
    installs = [line.split("pip\"", 1)[1] for line in script.splitlines()
                if "/bin/pip\" install" in line]
    assert len(installs) == 2
    assert all(flag in installs[0] for flag in
               ("--require-hashes", "--no-deps", "--only-binary=:all:", "requirements.lock"))
    assert all(flag in installs[1] for flag in ("--no-deps", "--no-index",
                                                "--no-build-isolation"))
    warm_up = next(line for line in script.splitlines()
                   if "edge.warm_up" in line and not line.lstrip().startswith("#"))
    # from a neutral directory and with -P: never the checkout install.sh was run from
    assert warm_up.lstrip().startswith("(cd /var/cache/rockbreaker && ")
    assert '/bin/python" -P -m edge.warm_up' in warm_up
