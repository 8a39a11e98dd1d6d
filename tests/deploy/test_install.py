"""tools/install.sh in --prefix mode: idempotent, keeps edited configuration, uninstalls exactly
what its manifest lists, and --dry-run changes nothing."""

import hashlib
import os
import shutil
import stat
import subprocess
from pathlib import Path

import pytest

from gimbal_vbac.config import load_config

REPO = Path(__file__).resolve().parents[2]
SCRIPT = REPO / "tools" / "install.sh"
UNITS = ("gimbal-vbac.service", "gimbal-vbac-ui.service")


@pytest.fixture(scope="module")
def path_without_systemd(tmp_path_factory) -> str:
    """A PATH with every command of this machine except systemctl and udevadm."""
    bindir = tmp_path_factory.mktemp("bin")
    for d in os.environ.get("PATH", "").split(os.pathsep):
        if not os.path.isdir(d):
            continue
        for name in os.listdir(d):
            target = os.path.join(d, name)
            if name in ("systemctl", "udevadm") or (bindir / name).exists():
                continue
            if os.access(target, os.X_OK) and not os.path.isdir(target):
                (bindir / name).symlink_to(target)
    return str(bindir)


def run(*args: str, path: str | None = None, env: dict | None = None, script: Path = SCRIPT,
        check: bool = True) -> subprocess.CompletedProcess:
    e = dict(os.environ)
    if path is not None:
        e["PATH"] = path
    e.update(env or {})
    proc = subprocess.run(["bash", str(script), *args], capture_output=True, text=True, env=e,
                          timeout=120)
    if check:
        assert proc.returncode == 0, proc.stdout + proc.stderr
    return proc


def snapshot(root: Path) -> dict[str, tuple]:
    """Every path under root with its type, mode and content (hash) or link target."""
    out = {}
    if not root.exists():
        return out
    for p in sorted(root.rglob("*")):
        st = p.lstat()
        rel = str(p.relative_to(root))
        if stat.S_ISLNK(st.st_mode):
            out[rel] = ("link", os.readlink(p))
        elif stat.S_ISDIR(st.st_mode):
            out[rel] = ("dir", stat.S_IMODE(st.st_mode))
        else:
            out[rel] = ("file", stat.S_IMODE(st.st_mode), hashlib.sha256(p.read_bytes()).hexdigest())
    return out


def shipped_config() -> str:
    return (REPO / "configs" / "default.yaml").read_text().replace("file: ../calib/", "file: ")


def manifest_items(prefix: Path) -> dict[str, str]:
    lines = (prefix / "opt/gimbal-vbac/install-manifest").read_text().splitlines()
    return {line.split("\t")[2]: line.split("\t")[0] for line in lines if not line.startswith("#")}


def test_install_twice_edit_and_uninstall(tmp_path, path_without_systemd):
    prefix = tmp_path / "root"
    etc = prefix / "etc/gimbal-vbac"
    first = run("--prefix", str(prefix), "--no-venv", path=path_without_systemd)
    assert "systemctl not found" in first.stdout and "udev rules not reloaded" in first.stdout
    assert "not creating the 'gimbal' user" in first.stdout
    # What is installed, and the configuration works where it landed.
    assert (etc / "config.yaml").read_text() == shipped_config()
    cfg = load_config(etc / "config.yaml")
    assert Path(cfg.calibration.file) == etc / "camera_640x480.yaml"
    for unit in UNITS:
        assert (prefix / "etc/systemd/system" / unit).read_bytes() == \
            (REPO / "systemd" / unit).read_bytes()
    assert "--config /etc/gimbal-vbac/config.yaml" in (prefix / "etc/systemd/system" /
                                                        UNITS[0]).read_text()
    assert (prefix / "etc/udev/rules.d/99-gimbal-vbac.rules").is_file()
    assert (prefix / "opt/gimbal-vbac/docs/deploy.md").is_file()
    items = manifest_items(prefix)
    assert items[str(etc / "config.yaml")] == "conf"
    assert items[str(prefix / "etc/systemd/system" / UNITS[0])] == "file"
    assert not any(kind in ("enabled", "masked", "user") for kind in items.values())

    # Idempotent: the second run changes nothing, not even the manifest.
    before = snapshot(prefix)
    run("--prefix", str(prefix), "--no-venv", path=path_without_systemd)
    assert snapshot(prefix) == before
    assert not (etc / "config.yaml.new").exists()

    # Things that are not ours, placed beside ours: uninstall must leave them.
    (etc / "notes.txt").write_text("mine\n")
    (prefix / "etc/systemd/system/other.service").write_text("[Unit]\n")

    # Edit the config: kept on re-install, the new default goes beside it.
    edited = shipped_config().replace("level: INFO", "level: DEBUG")
    assert edited != shipped_config()
    (etc / "config.yaml").write_text(edited)
    third = run("--prefix", str(prefix), "--no-venv", path=path_without_systemd)
    assert "config.yaml.new" in third.stdout
    assert (etc / "config.yaml").read_text() == edited
    assert (etc / "config.yaml.new").read_text() == shipped_config()
    after_edit = snapshot(prefix)
    run("--prefix", str(prefix), "--no-venv", path=path_without_systemd)
    assert snapshot(prefix) == after_edit, "idempotent with an edited config too"

    # Uninstall: what the manifest lists goes; the edited config and foreign files stay.
    out = run("--prefix", str(prefix), "--uninstall", path=path_without_systemd)
    assert "kept" in out.stdout
    left = {k for k, v in snapshot(prefix).items() if v[0] != "dir"}
    assert left == {"etc/gimbal-vbac/config.yaml", "etc/gimbal-vbac/notes.txt",
                    "etc/systemd/system/other.service"}
    assert (etc / "config.yaml").read_text() == edited
    assert not (prefix / "opt").exists(), "empty directories we created are removed"
    assert not (prefix / "etc/udev").exists()
    # Nothing installed any more: a second uninstall says so.
    again = run("--prefix", str(prefix), "--uninstall", path=path_without_systemd, check=False)
    assert again.returncode == 1 and "no manifest" in again.stderr


def test_uninstall_of_unedited_install_leaves_nothing(tmp_path, path_without_systemd):
    prefix = tmp_path / "root"
    run("--prefix", str(prefix), "--no-venv", path=path_without_systemd)
    run("--prefix", str(prefix), "--uninstall", path=path_without_systemd)
    assert not prefix.exists(), snapshot(prefix)


def test_dry_run_changes_nothing(tmp_path, path_without_systemd):
    prefix = tmp_path / "root"
    out = run("--prefix", str(prefix), "--no-venv", "--dry-run", path=path_without_systemd)
    assert "would install" in out.stdout and "nothing changed" in out.stdout
    assert not prefix.exists()
    run("--prefix", str(prefix), "--no-venv", path=path_without_systemd)
    (prefix / "etc/gimbal-vbac/config.yaml").write_text("calibration: {file: x.yaml}\n")
    before = snapshot(prefix)
    run("--prefix", str(prefix), "--no-venv", "--dry-run", path=path_without_systemd)
    assert snapshot(prefix) == before
    out = run("--prefix", str(prefix), "--uninstall", "--dry-run", path=path_without_systemd)
    assert "would remove" in out.stdout
    assert snapshot(prefix) == before


def test_unedited_default_is_upgraded_in_place(tmp_path, path_without_systemd):
    """A newer shipped default replaces a config nobody edited (no .new); an edited one stays."""
    src = tmp_path / "src"
    for rel in ("tools/install.sh", "configs/default.yaml", "calib/camera_640x480.yaml",
                "docs/deploy.md", "docs/config.md", "systemd/gimbal-vbac.service",
                "systemd/gimbal-vbac-ui.service", "systemd/99-gimbal-vbac.rules"):
        (src / rel).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(REPO / rel, src / rel)
    script = src / "tools/install.sh"
    prefix = tmp_path / "root"
    etc = prefix / "etc/gimbal-vbac"
    run("--prefix", str(prefix), "--no-venv", path=path_without_systemd, script=script)
    # The user recalibrates the camera (the calibration file is configuration too).
    (etc / "camera_640x480.yaml").write_text("%YAML 1.2\n---\n# my calibration\n")
    # A new release changes the shipped default config and calibration.
    default = src / "configs/default.yaml"
    default.write_text(default.read_text().replace("level: INFO", "level: WARNING"))
    (src / "calib/camera_640x480.yaml").write_text("%YAML 1.2\n---\n# new nominal\n")
    out = run("--prefix", str(prefix), "--no-venv", path=path_without_systemd, script=script)
    assert "update" in out.stdout
    assert "level: WARNING" in (etc / "config.yaml").read_text()
    assert not (etc / "config.yaml.new").exists()
    assert (etc / "camera_640x480.yaml").read_text() == "%YAML 1.2\n---\n# my calibration\n"
    assert (etc / "camera_640x480.yaml.new").read_text() == "%YAML 1.2\n---\n# new nominal\n"
    # The user reverts to the default: the stale .new goes on the next run.
    shutil.copy2(etc / "camera_640x480.yaml.new", etc / "camera_640x480.yaml")
    run("--prefix", str(prefix), "--no-venv", path=path_without_systemd, script=script)
    assert not (etc / "camera_640x480.yaml.new").exists()


@pytest.mark.skipif(shutil.which("systemctl") is None, reason="systemctl not installed")
def test_units_enabled_offline_with_systemctl_root(tmp_path):
    """With systemctl, --prefix mode enables units with `systemctl --root` (no daemon needed)."""
    prefix = tmp_path / "root"
    sysdir = prefix / "etc/systemd/system"
    sysdir.mkdir(parents=True)
    (sysdir / "getty@tty2.service").symlink_to("/dev/null")     # the admin's own mask
    run("--prefix", str(prefix), "--no-venv")
    for unit in UNITS:
        assert (sysdir / "multi-user.target.wants" / unit).is_symlink()
    assert os.readlink(sysdir / "getty@tty1.service") == "/dev/null", "UI owns tty1"
    items = manifest_items(prefix)
    assert items["getty@tty1.service"] == "masked" and items[UNITS[0]] == "enabled"
    before = snapshot(prefix)
    run("--prefix", str(prefix), "--no-venv")
    assert snapshot(prefix) == before
    run("--prefix", str(prefix), "--uninstall")
    assert snapshot(prefix) == {"etc": ("dir", 0o755), "etc/systemd": ("dir", 0o755),
                                "etc/systemd/system": ("dir", 0o755),
                                "etc/systemd/system/getty@tty2.service": ("link", "/dev/null")}


def test_venv_step(tmp_path, path_without_systemd):
    """The venv step with a stand-in python whose pip records what it was asked to install."""
    fake = tmp_path / "fake-python"
    fake.write_text(
        "#!/bin/sh\n"
        "# usage: fake-python -m venv DIR\n"
        'mkdir -p "$3/bin"\n'
        'printf \'#!/bin/sh\\necho "$@" >> "%s/pip.log"\\n\' "$3" > "$3/bin/pip"\n'
        'printf \'#!/bin/sh\\n\' > "$3/bin/python"\n'
        'chmod +x "$3/bin/pip" "$3/bin/python"\n')
    fake.chmod(0o755)
    prefix = tmp_path / "root"
    venv = prefix / "opt/gimbal-vbac/venv"
    env = {"PYTHON": str(fake)}
    run("--prefix", str(prefix), path=path_without_systemd, env=env)
    assert (venv / "pip.log").read_text().split() == ["install", "--quiet", "--upgrade", str(REPO)]
    link = prefix / "usr/local/bin/gimbal-vbac"
    assert os.readlink(link) == "/opt/gimbal-vbac/venv/bin/gimbal-vbac"
    run("--prefix", str(prefix), path=path_without_systemd, env=env)   # venv exists: pip only
    assert len((venv / "pip.log").read_text().splitlines()) == 2
    run("--prefix", str(prefix), "--uninstall", path=path_without_systemd)
    assert not prefix.exists()


def test_bad_option_is_a_usage_error():
    proc = run("--frobnicate", check=False)
    assert proc.returncode == 2 and proc.stderr.strip() == \
        "install.sh: unknown option '--frobnicate' (see --help)"
    assert run("--help").stdout.startswith("usage: tools/install.sh")


@pytest.mark.skipif(shutil.which("shellcheck") is None, reason="shellcheck not installed")
def test_shellcheck():
    proc = subprocess.run(["shellcheck", str(SCRIPT)], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stdout


# -- the Arduino's udev rule pinned to a USB serial number ------------------------------------

def udev_symlinks(rules: str, device: dict[str, str]) -> list[str]:
    """SYMLINK+= of the rules whose every ==-match holds for ``device`` (a flat dict of
    SUBSYSTEM / ATTRS{x} / ENV{x} values, as `udevadm info -a` would show on one parent);
    values are fnmatch globs as in udev(7). Enough of udev to see which device gets a name."""
    import fnmatch
    import re
    links = []
    for line in rules.splitlines():
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        pairs = re.findall(r'([A-Z_]+(?:\{[^}]*\})?)\s*(==|!=|\+=|=)\s*"([^"]*)"', line)
        ok = all(fnmatch.fnmatchcase(device.get(k.replace("ATTRS{", "ATTR{"), device.get(k, "")), v)
                 if op == "==" else True for k, op, v in pairs)
        if ok:
            links += [v for k, op, v in pairs if k == "SYMLINK" and op == "+="]
    return links


def micro(serial: str) -> dict[str, str]:
    return {"SUBSYSTEM": "tty", "ATTRS{idVendor}": "2341", "ATTRS{idProduct}": "8037",
            "ATTRS{serial}": serial}


def installed_rules(prefix: Path) -> str:
    return (prefix / "etc/udev/rules.d/99-gimbal-vbac.rules").read_text()


def test_arduino_serial_pins_the_name_to_one_board(tmp_path, path_without_systemd):
    prefix = tmp_path / "root"
    generic = (REPO / "systemd/99-gimbal-vbac.rules").read_text()
    # Without the flag any Micro is the gimbal's (the shipped rule)...
    assert udev_symlinks(generic, micro("A")) == ["gimbal-arduino"]
    assert udev_symlinks(generic, micro("B")) == ["gimbal-arduino"]
    out = run("--prefix", str(prefix), "--no-venv", "--arduino-serial", "85735313632351F0B1A1",
              path=path_without_systemd)
    assert "serial number 85735313632351F0B1A1" in out.stdout
    rules = installed_rules(prefix)
    # ...with it only that one: a second Micro gets no name, the bootloader rule is unchanged.
    assert udev_symlinks(rules, micro("85735313632351F0B1A1")) == ["gimbal-arduino"]
    assert udev_symlinks(rules, micro("95032303737351F0E0E1")) == []
    boot = dict(micro("x"), **{"ATTRS{idProduct}": "0037"})
    assert udev_symlinks(rules, boot) == ["gimbal-arduino-bootloader"]
    assert [a for a, b in zip(generic.splitlines(), rules.splitlines()) if a != b] == \
        [line for line in generic.splitlines() if line.startswith('SUBSYSTEM=="tty", ATTRS{idVendor}=="2341", ATTRS{idProduct}=="8037"')]
    # A later run without the flag keeps the choice (idempotent), and uninstall removes it.
    before = snapshot(prefix)
    out = run("--prefix", str(prefix), "--no-venv", path=path_without_systemd)
    assert snapshot(prefix) == before and "85735313632351F0B1A1" in out.stdout
    run("--prefix", str(prefix), "--uninstall", path=path_without_systemd)
    assert not prefix.exists()


def fake_sysfs(root: Path, boards: list[tuple[str, str, str | None]]) -> Path:
    """/sys/bus/usb/devices with one directory per (vid, pid, serial) board."""
    for i, (vid, pid, serial) in enumerate(boards):
        d = root / "bus/usb/devices" / f"1-1.{i + 1}"
        d.mkdir(parents=True)
        (d / "idVendor").write_text(vid + "\n")
        (d / "idProduct").write_text(pid + "\n")
        if serial is not None:
            (d / "serial").write_text(serial + "\n")
    (root / "bus/usb/devices").mkdir(parents=True, exist_ok=True)
    return root


def test_arduino_serial_auto_reads_the_one_board_plugged_in(tmp_path, path_without_systemd):
    prefix = tmp_path / "root"
    sysfs = fake_sysfs(tmp_path / "sys", [("046d", "0825", "CAM1"), ("2341", "8037", "SN42")])
    run("--prefix", str(prefix), "--no-venv", "--arduino-serial", "auto",
        path=path_without_systemd, env={"SYSFS": str(sysfs)})
    assert udev_symlinks(installed_rules(prefix), micro("SN42")) == ["gimbal-arduino"]
    assert udev_symlinks(installed_rules(prefix), micro("SN43")) == []


@pytest.mark.parametrize("boards, message", [
    ([], "no Arduino Micro (2341:8037) is plugged in"),
    ([("2341", "8037", "SN1"), ("2341", "8037", "SN2")], "2 Arduino Micros are plugged in (SN1 SN2"),
])
def test_arduino_serial_auto_needs_exactly_one_board(tmp_path, path_without_systemd, boards,
                                                     message):
    sysfs = fake_sysfs(tmp_path / "sys", boards)
    proc = run("--prefix", str(tmp_path / "root"), "--no-venv", "--arduino-serial", "auto",
               path=path_without_systemd, env={"SYSFS": str(sysfs)}, check=False)
    assert proc.returncode == 1 and message in proc.stderr, proc.stderr
    assert not (tmp_path / "root").exists(), "nothing installed"



@pytest.mark.parametrize("value", ['x"y', "a*", "two words", ""])
def test_arduino_serial_rejects_what_udev_would_misread(tmp_path, value):
    proc = run("--prefix", str(tmp_path / "root"), "--no-venv", "--arduino-serial", value,
               check=False)
    assert proc.returncode == 2 and len(proc.stderr.strip().splitlines()) == 1
    assert "--arduino-serial" in proc.stderr
    assert not (tmp_path / "root").exists()
