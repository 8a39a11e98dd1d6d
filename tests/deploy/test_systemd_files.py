"""systemd units and udev rules: required settings, cross-checks with the config defaults, and
`systemd-analyze verify` / `udevadm verify` when those tools are installed."""

import re
import shutil
import subprocess
from pathlib import Path

import pytest

from gimbal_vbac.config import CameraConfig, SerialConfig, TelemetryConfig
from gimbal_vbac.service.sdnotify import Notifier

REPO = Path(__file__).resolve().parents[2]
UNIT = REPO / "systemd" / "gimbal-vbac.service"
UI_UNIT = REPO / "systemd" / "gimbal-vbac-ui.service"
RULES = REPO / "systemd" / "99-gimbal-vbac.rules"
EXEC = "/opt/gimbal-vbac/venv/bin/gimbal-vbac"


def parse_unit(path: Path) -> dict[str, dict[str, list[str]]]:
    """systemd.syntax(7): sections, repeatable keys (kept in order), '\\' continuations."""
    sections: dict[str, dict[str, list[str]]] = {}
    current = None
    pending = ""
    for n, raw in enumerate(path.read_text().splitlines(), 1):
        line = pending + raw.strip()
        pending = ""
        if line.endswith("\\"):
            pending = line[:-1] + " "
            continue
        if not line or line[0] in "#;":
            continue
        if line.startswith("["):
            assert line.endswith("]"), f"{path.name}:{n}: bad section header"
            current = sections.setdefault(line[1:-1], {})
            continue
        assert current is not None, f"{path.name}:{n}: assignment before any section"
        key, eq, value = line.partition("=")
        assert eq and re.fullmatch(r"[A-Za-z][A-Za-z0-9]*", key.strip()), \
            f"{path.name}:{n}: expected Key=value, got {raw!r}"
        current.setdefault(key.strip(), []).append(value.strip())
    return sections


def one(unit: dict, section: str, key: str) -> str:
    values = unit[section].get(key)
    assert values, f"[{section}] {key}= missing"
    return values[-1]


def words(unit: dict, section: str, key: str) -> list[str]:
    return " ".join(unit.get(section, {}).get(key, [])).split()


@pytest.fixture(scope="module")
def ctl():
    return parse_unit(UNIT)


@pytest.fixture(scope="module")
def ui():
    return parse_unit(UI_UNIT)


def test_controller_unit_readiness_watchdog_restart(ctl):
    s = "Service"
    assert one(ctl, s, "Type") == "notify"
    assert one(ctl, s, "NotifyAccess") == "main"
    assert one(ctl, s, "ExecStart") == f"{EXEC} run --config /etc/gimbal-vbac/config.yaml"
    assert one(ctl, s, "Restart") == "on-failure"
    assert float(one(ctl, s, "RestartSec")) > 0
    assert int(one(ctl, "Unit", "StartLimitBurst")) >= 1
    assert float(one(ctl, "Unit", "StartLimitIntervalSec")) > 0
    # What Notifier makes of the WATCHDOG_USEC systemd derives from WatchdogSec=.
    wd_s = float(one(ctl, s, "WatchdogSec"))
    n = Notifier({"NOTIFY_SOCKET": "/run/systemd/notify", "WATCHDOG_USEC": str(int(wd_s * 1e6))})
    assert n.watchdog_interval_s == wd_s / 2
    assert n.watchdog_interval_s > 5 / 45, "pings must be far apart compared with a 45 fps frame"
    assert "multi-user.target" in words(ctl, "Install", "WantedBy")


def test_controller_unit_user_directories_hardening(ctl):
    s = "Service"
    assert one(ctl, s, "User") == "gimbal"
    assert {"video", "dialout"} <= set(words(ctl, s, "SupplementaryGroups"))
    assert one(ctl, s, "RuntimeDirectory") == "gimbal-vbac"
    assert one(ctl, s, "RuntimeDirectoryMode") == "0750"
    # The control socket's default path lives in the runtime directory.
    assert TelemetryConfig().socket_path.startswith("/run/gimbal-vbac/")
    for key, value in [("NoNewPrivileges", "yes"), ("ProtectSystem", "strict"),
                       ("ProtectHome", "yes"), ("PrivateTmp", "yes")]:
        assert one(ctl, s, key) == value, key
    # Writable: state and logs only (StateDirectory/LogsDirectory are exempt from
    # ProtectSystem=strict, see systemd.exec(5)); no other ReadWritePaths.
    assert one(ctl, s, "StateDirectory") == "gimbal-vbac"
    assert one(ctl, s, "LogsDirectory") == "gimbal-vbac"
    assert words(ctl, s, "ReadWritePaths") in ([], ["/var/lib/gimbal-vbac", "/var/log/gimbal-vbac"])
    # PrivateDevices= would hide /dev/gimbal-*; devices are allow-listed by group instead.
    assert ctl[s].get("PrivateDevices", ["no"])[-1] in ("no", "false", "0")
    assert one(ctl, s, "DevicePolicy") == "closed"
    allowed = ctl[s]["DeviceAllow"]
    assert "char-video4linux rw" in allowed and "char-ttyACM rw" in allowed


def test_ui_unit_on_tty1_and_independent_of_the_controller(ctl, ui):
    s = "Service"
    assert one(ui, s, "ExecStart").startswith(f"{EXEC} tui")
    assert one(ui, s, "TTYPath") == "/dev/tty1"
    assert one(ui, s, "StandardInput") == "tty"
    assert one(ui, s, "StandardOutput") == "tty"
    assert one(ui, s, "TTYReset") == "yes"
    assert one(ui, s, "TTYVHangup") == "yes"
    assert one(ui, s, "Restart") == "always"
    assert "getty@tty1.service" in words(ui, "Unit", "Conflicts")
    assert "gimbal-vbac.service" in words(ui, "Unit", "Wants")
    assert "gimbal-vbac.service" in words(ui, "Unit", "After")
    # The controller must survive the UI: no hard dependency in either direction.
    for key in ("Requires", "Requisite", "BindsTo", "PartOf", "Upholds"):
        assert "gimbal-vbac.service" not in words(ui, "Unit", key), key
        assert "gimbal-vbac-ui.service" not in words(ctl, "Unit", key), key
    assert one(ui, s, "User") == "gimbal"
    assert one(ui, s, "NoNewPrivileges") == "yes"


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="systemd-analyze not installed")
def test_systemd_analyze_verify(tmp_path):
    """Copies with ExecStart pointing at a stub (verify checks that the binary exists)."""
    stub = tmp_path / "bin" / "gimbal-vbac"
    stub.parent.mkdir()
    stub.write_text("#!/bin/sh\nexit 0\n")
    stub.chmod(0o755)
    copies = []
    for unit in (UNIT, UI_UNIT):
        copy = tmp_path / unit.name
        copy.write_text(unit.read_text().replace(EXEC, str(stub)))
        copies.append(str(copy))
    proc = subprocess.run(["systemd-analyze", "verify", "--man=no", *copies],
                          capture_output=True, text=True, timeout=60)
    ours = [line for line in (proc.stdout + proc.stderr).splitlines()
            if "gimbal-vbac" in line]
    assert proc.returncode == 0 and not ours, proc.stdout + proc.stderr


# ---------------------------------------------------------------------------------------------
# udev rules
# ---------------------------------------------------------------------------------------------

_UDEV_KEYS = {"ACTION", "DEVPATH", "KERNEL", "NAME", "SYMLINK", "SUBSYSTEM", "DRIVER", "ATTR",
              "SYSCTL", "KERNELS", "SUBSYSTEMS", "DRIVERS", "ATTRS", "TAGS", "ENV", "CONST", "TAG",
              "TEST", "PROGRAM", "RESULT", "OWNER", "GROUP", "MODE", "SECLABEL", "RUN", "LABEL",
              "GOTO", "IMPORT", "OPTIONS"}
_TOKEN = re.compile(r'\s*([A-Z]+)(?:\{([^}]+)\})?\s*(==|!=|\+=|-=|:=|=)\s*"([^"]*)"\s*(?:,|$)')
_MATCH_ONLY = {"ACTION", "DEVPATH", "KERNEL", "SUBSYSTEM", "DRIVER", "KERNELS", "SUBSYSTEMS",
               "DRIVERS", "ATTRS", "TAGS", "CONST", "TEST", "PROGRAM", "RESULT"}


def parse_rules(path: Path) -> list[list[tuple[str, str, str, str]]]:
    rules = []
    for n, line in enumerate(path.read_text().splitlines(), 1):
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        tokens, pos = [], 0
        while pos < len(line):
            m = _TOKEN.match(line, pos)
            assert m, f"{path.name}:{n}: cannot parse at column {pos + 1}: {line[pos:]!r}"
            key, attr, op, value = m.groups()
            assert key in _UDEV_KEYS, f"{path.name}:{n}: unknown key {key}"
            if key in _MATCH_ONLY:
                assert op in ("==", "!="), f"{path.name}:{n}: {key} is match-only, got {op}"
            tokens.append((key, attr or "", op, value))
            pos = m.end()
        assert any(op in ("==", "!=") for _, _, op, _ in tokens), f"{path.name}:{n}: no match"
        rules.append(tokens)
    return rules


def find_rule(rules, **match):
    for r in rules:
        d = {(k, a): v for k, a, op, v in r if op in ("==",)}
        if all(d.get(tuple(key.split(":")) if ":" in key else (key, "")) == v
               for key, v in match.items()):
            return {(k, a): (op, v) for k, a, op, v in r}
    raise AssertionError(f"no rule matching {match}")


def test_udev_rules_arduino_bootloader_camera():
    rules = parse_rules(RULES)
    for product, link in [("8037", "gimbal-arduino"), ("0037", "gimbal-arduino-bootloader")]:
        tty = find_rule(rules, SUBSYSTEM="tty", **{"ATTRS:idVendor": "2341",
                                                   "ATTRS:idProduct": product})
        assert tty[("SYMLINK", "")] == ("+=", link)
        assert tty[("ENV", "ID_MM_DEVICE_IGNORE")] == ("=", "1")
        assert tty[("GROUP", "")] == ("=", "dialout") and tty[("MODE", "")] == ("=", "0660")
        usb = find_rule(rules, SUBSYSTEM="usb", **{"ATTR:idVendor": "2341",
                                                   "ATTR:idProduct": product})
        assert usb[("ENV", "ID_MM_DEVICE_IGNORE")] == ("=", "1")
    cam = find_rule(rules, SUBSYSTEM="video4linux")
    assert cam[("ENV", "ID_V4L_CAPABILITIES")] == ("==", "*:capture:*"), "capture node only"
    assert cam[("SYMLINK", "")] == ("+=", "gimbal-camera")
    assert cam[("GROUP", "")] == ("=", "video")
    # The config defaults use exactly these links.
    assert CameraConfig().device == "/dev/gimbal-camera"
    assert SerialConfig().port == "/dev/gimbal-arduino"
    text = RULES.read_text()
    assert "ID_VENDOR_ID" in text and "ID_PATH" in text, "comment on pinning one camera"


def test_udev_parser_rejects_bad_lines(tmp_path):
    bad = tmp_path / "bad.rules"
    for line in ['SUBSYSTEM="tty", SYMLINK+="x"',              # assignment to a match-only key
                 'SUBSYSTEM=="tty" SYMLINK+="x"',               # missing comma
                 'SUBSYSTEM=="tty", SYMLNK+="x"',               # typo
                 "SUBSYSTEM=='tty'"]:                           # wrong quotes
        bad.write_text(line + "\n")
        with pytest.raises(AssertionError):
            parse_rules(bad)


def _udev_parse_messages(rules_dir: Path) -> str:
    """udev's own rule parser on the files in ``rules_dir``, for udev < 254 (no `udevadm
    verify`): `udevadm test` reads every rules directory, so the files are bind-mounted on
    /run/udev/rules.d in a private mount namespace (root; the bind mount is gone with the
    namespace, /run/udev/rules.d may be left as an empty directory). Returns its log: each
    problem is a line ``/run/udev/rules.d/FILE:LINE message``; None where the namespace
    cannot be made (not root)."""
    script = ("mkdir -p /run/udev/rules.d && mount --bind \"$0\" /run/udev/rules.d && "
              "udevadm test --action=add /sys/class/tty/tty0")
    probe = subprocess.run(["unshare", "-m", "true"], capture_output=True, timeout=60)
    if probe.returncode != 0:
        return None
    proc = subprocess.run(["unshare", "-m", "sh", "-c", script, str(rules_dir)],
                          capture_output=True, text=True, timeout=120)
    return proc.stdout + proc.stderr


@pytest.mark.skipif(shutil.which("udevadm") is None, reason="udevadm not installed")
def test_udevadm_verify(tmp_path):
    probe = subprocess.run(["udevadm", "verify", "--help"], capture_output=True, timeout=60)
    if probe.returncode == 0:
        proc = subprocess.run(["udevadm", "verify", str(RULES)], capture_output=True, text=True,
                              timeout=60)
        assert proc.returncode == 0, proc.stdout + proc.stderr
        return
    # udev 252 (Debian 12): its parser through `udevadm test`, held to a broken copy first.
    # Under its own name: an installed /etc/udev/rules.d/99-gimbal-vbac.rules (tools/install.sh)
    # would override a /run copy of the same name, and udev would skip ours.
    name = "99-gimbal-vbac-under-test.rules"
    good, bad = tmp_path / "good", tmp_path / "bad"
    good.mkdir(), bad.mkdir()
    shutil.copy(RULES, good / name)
    (bad / name).write_text(RULES.read_text() + 'SUBSYSTEM=="tty", BOGUSKEY="x"\n')
    log_bad = _udev_parse_messages(bad)
    if log_bad is None:
        pytest.skip("udev < 254 and no private mount namespace (needs root) to run its parser")
    assert f"Reading rules file: /run/udev/rules.d/{name}" in log_bad, log_bad[-2000:]
    assert f"/run/udev/rules.d/{name}:" in log_bad and "BOGUSKEY" in log_bad, log_bad[-2000:]
    log_good = _udev_parse_messages(good)
    assert f"Reading rules file: /run/udev/rules.d/{name}" in log_good
    problems = [ln for ln in log_good.splitlines() if ln.startswith(f"/run/udev/rules.d/{name}:")]
    assert problems == [], problems
