#!/usr/bin/env bash
# Install gimbal-vbac on the board: venv, config, systemd units, udev rules (docs/deploy.md).
#
# Idempotent: running it again changes nothing that is already right. Configuration files are
# never overwritten once edited: an unedited default is upgraded in place, an edited one is
# kept and the new default is written beside it as FILE.new. Everything installed is listed
# in a manifest (/opt/gimbal-vbac/install-manifest), and --uninstall removes exactly what it
# lists -- files still as installed; edited configuration stays.
set -euo pipefail

usage() {
    cat <<'EOF'
usage: tools/install.sh [--prefix DIR] [--dry-run] [--no-venv] [--no-user]
                        [--arduino-serial SERIAL|auto] [--uninstall]

  --prefix DIR  install everything below DIR (a staging tree or a test): no user is created,
                the live system is never touched; units are enabled with `systemctl --root`
                when systemctl exists, udev is not reloaded
  --dry-run     print what would be done, change nothing
  --no-venv     skip creating the venv and pip install (tests)
  --no-user     do not create the 'gimbal' system user
  --arduino-serial SERIAL
                /dev/gimbal-arduino only for the Arduino Micro with this USB serial number
                (udevadm info --query=property --name=/dev/ttyACM0 | grep ID_SERIAL_SHORT),
                so a second Micro does not take the gimbal's name; 'auto' reads it from the
                one Micro plugged in (an error when none or several are). Without it a
                serial chosen by an earlier run is kept; else any Micro matches.
  --uninstall   remove what the manifest lists (edited configuration is kept)
  -h, --help    this text

Environment: PYTHON (default python3) creates the venv; SYSFS (default /sys) is where
--arduino-serial auto looks for USB devices.
EOF
}

NAME=gimbal-vbac
SERVICE_USER=gimbal
UNITS=(gimbal-vbac.service gimbal-vbac-ui.service)
CONSOLE_GETTY=getty@tty1.service
SRC=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
PYTHON=${PYTHON:-python3}
SYSFS=${SYSFS:-/sys}
# The Arduino Micro running our firmware (the Caterina bootloader is 2341:0037).
MICRO_VID=2341 MICRO_PID=8037

PREFIX="" UNINSTALL=0 DRY=0 WITH_VENV=1 WITH_USER=1 ARDUINO_SERIAL=
while (($#)); do
    case $1 in
        --prefix) [[ $# -ge 2 && -n $2 ]] || { echo "install.sh: --prefix needs a directory" >&2; exit 2; }
                  PREFIX=$2; shift 2 ;;
        --prefix=*) PREFIX=${1#--prefix=}; shift ;;
        --uninstall) UNINSTALL=1; shift ;;
        --dry-run|-n) DRY=1; shift ;;
        --no-venv) WITH_VENV=0; shift ;;
        --no-user) WITH_USER=0; shift ;;
        --arduino-serial) [[ $# -ge 2 && -n $2 ]] || { echo "install.sh: --arduino-serial needs a serial number or 'auto'" >&2; exit 2; }
                          ARDUINO_SERIAL=$2; shift 2 ;;
        --arduino-serial=*) ARDUINO_SERIAL=${1#--arduino-serial=}; shift ;;
        -h|--help) usage; exit 0 ;;
        *) echo "install.sh: unknown option '$1' (see --help)" >&2; exit 2 ;;
    esac
done
# A udev match value: no quotes, globs or spaces (udev would read them as syntax or patterns).
SERIAL_RE='^[A-Za-z0-9._:-]{1,64}$'
if [[ -n $ARDUINO_SERIAL && $ARDUINO_SERIAL != auto && ! $ARDUINO_SERIAL =~ $SERIAL_RE ]]; then
    echo "install.sh: --arduino-serial: expected 1 to 64 of A-Z a-z 0-9 . _ : - or 'auto', got '$ARDUINO_SERIAL'" >&2
    exit 2
fi
if [[ -n $PREFIX ]]; then
    [[ $PREFIX == /* ]] || PREFIX=$PWD/$PREFIX
    PREFIX=${PREFIX%/}
fi

OPT=$PREFIX/opt/$NAME
VENV=$OPT/venv
ETC=$PREFIX/etc/$NAME
UNIT_DIR=$PREFIX/etc/systemd/system
UDEV_DIR=$PREFIX/etc/udev/rules.d
BIN_LINK=$PREFIX/usr/local/bin/$NAME
MANIFEST=$OPT/install-manifest

say() { printf 'install.sh: %s\n' "$*"; }
die() { printf 'install.sh: error: %s\n' "$*" >&2; exit 1; }
# act DESCRIPTION CMD...: do it (or, with --dry-run, only say it).
act() {
    local what=$1; shift
    if ((DRY)); then say "would $what"; else say "$what"; "$@"; fi
}
sha() { sha256sum "$1" | cut -d' ' -f1; }

# Tools: in --prefix mode the live system is off limits; without systemd, skip with a note.
SYSTEMCTL=$(command -v systemctl || true)
UDEVADM=$(command -v udevadm || true)
SCTL=()
if [[ -n $SYSTEMCTL ]]; then
    if [[ -n $PREFIX ]]; then SCTL=("$SYSTEMCTL" "--root=$PREFIX"); else SCTL=("$SYSTEMCTL"); fi
fi
SYSTEMD_RUNNING=0
if [[ -z $PREFIX && -d /run/systemd/system && -n $SYSTEMCTL ]]; then SYSTEMD_RUNNING=1; fi

if [[ -z $PREFIX && $DRY -eq 0 && $(id -u) -ne 0 ]]; then
    die "run as root (or use --prefix DIR / --dry-run)"
fi
if [[ -n $PREFIX && $WITH_USER -eq 1 ]]; then
    say "note: --prefix mode: not creating the '$SERVICE_USER' user"
    WITH_USER=0
fi

# ---------------------------------------------------------------------------------------------
# Manifest: one line per item, "KIND<TAB>SHA256-or--<TAB>PATH-or-NAME", sorted by item.
# KIND: dir (created by us), file, conf (configuration: kept when edited), tree (the venv),
# link, enabled (unit), masked (unit), user.
# ---------------------------------------------------------------------------------------------
declare -A OLD_HASH=() OLD_KIND=()
OLD_LINES=()
if [[ -f $MANIFEST ]]; then
    while IFS=$'\t' read -r kind hash item; do
        [[ -z $kind || $kind == \#* ]] && continue
        OLD_LINES+=("$kind"$'\t'"$hash"$'\t'"$item")
        OLD_HASH[$item]=$hash
        OLD_KIND[$item]=$kind
    done <"$MANIFEST"
fi
NEW_LINES=()
declare -A RECORDED=()
record() {  # record KIND HASH ITEM (once per item)
    if [[ -z ${RECORDED[$3]:-} ]]; then
        RECORDED[$3]=1
        NEW_LINES+=("$1"$'\t'"$2"$'\t'"$3")
    fi
}

declare -A DRY_MADE=()
make_dir() {  # make_dir DIR MODE: create and record it if we are the one creating it
    local dir=$1 mode=$2
    if [[ -n ${DRY_MADE[$dir]:-} ]]; then return 0; fi
    if [[ -d $dir ]]; then
        if [[ ${OLD_KIND[$dir]:-} == dir ]]; then record dir - "$dir"; fi
        return 0
    fi
    # Parents first, so each directory we create is recorded (and removed on uninstall).
    make_dir "$(dirname "$dir")" 0755
    act "create $dir" install -d -m "$mode" "$dir"
    if ((DRY)); then DRY_MADE[$dir]=1; fi
    record dir - "$dir"
}

install_file() {  # install_file SRC DEST MODE: ours, replaced when it differs
    local src=$1 dest=$2 mode=$3
    make_dir "$(dirname "$dest")" 0755
    if [[ -f $dest ]] && cmp -s "$src" "$dest"; then
        :
    else
        act "install $dest" install -m "$mode" "$src" "$dest"
    fi
    record file "$(sha "$src")" "$dest"
}

install_conf() {  # install_conf SRC DEST: configuration, never overwritten once edited
    local src=$1 dest=$2 new_hash cur_hash old_hash
    new_hash=$(sha "$src")
    old_hash=${OLD_HASH[$dest]:-}
    make_dir "$(dirname "$dest")" 0755
    if [[ ! -e $dest ]]; then
        act "install $dest" install -m "$CONF_MODE" "$src" "$dest"
        set_conf_owner "$dest"
        record conf "$new_hash" "$dest"
    else
        cur_hash=$(sha "$dest")
        if [[ $cur_hash == "$new_hash" ]]; then
            record conf "$new_hash" "$dest"
        elif [[ $cur_hash == "$old_hash" ]]; then
            # Still the default an earlier run installed: upgrade it in place.
            act "update $dest (unedited default)" install -m "$CONF_MODE" "$src" "$dest"
            set_conf_owner "$dest"
            record conf "$new_hash" "$dest"
        else
            # Edited (or never ours): keep it; list it only if we installed it originally.
            if [[ -n $old_hash ]]; then record conf "$old_hash" "$dest"; fi
            if [[ ! -f $dest.new ]] || ! cmp -s "$src" "$dest.new"; then
                act "install $dest.new" install -m "$CONF_MODE" "$src" "$dest.new"
            fi
            record file "$new_hash" "$dest.new"
            say "kept your edited $dest; the new default is $dest.new (diff -u $dest $dest.new)"
            return 0
        fi
    fi
    # Config matches the shipped default: a .new written by an earlier run is stale.
    if [[ -f $dest.new && ${OLD_KIND[$dest.new]:-} == file \
          && $(sha "$dest.new") == "${OLD_HASH[$dest.new]:-}" ]]; then
        act "remove stale $dest.new" rm -f "$dest.new"
    fi
}

# The serial numbers of the Arduino Micros plugged in (one per line), from sysfs.
micro_serials() {
    local dev
    for dev in "$SYSFS"/bus/usb/devices/*; do
        [[ -f $dev/idVendor && -f $dev/idProduct ]] || continue
        if [[ $(<"$dev/idVendor") == "$MICRO_VID" && $(<"$dev/idProduct") == "$MICRO_PID" ]]; then
            if [[ -f $dev/serial ]]; then cat "$dev/serial"; else echo "(no serial: ${dev##*/})"; fi
        fi
    done
}

# The serial the rule pins (or empty: any Micro): the flag, 'auto', or an earlier run's choice.
pick_arduino_serial() {
    local installed=$1 found n
    if [[ $ARDUINO_SERIAL == auto ]]; then
        found=$(micro_serials)
        n=$(grep -c . <<<"$found" || true)
        if ((n == 0)); then
            die "--arduino-serial auto: no Arduino Micro ($MICRO_VID:$MICRO_PID) is plugged in (looked in $SYSFS/bus/usb/devices)"
        elif ((n > 1)); then
            die "--arduino-serial auto: $n Arduino Micros are plugged in ($(tr '\n' ' ' <<<"$found")); unplug all but the gimbal's or pass --arduino-serial SERIAL"
        fi
        [[ $found =~ $SERIAL_RE ]] || die "--arduino-serial auto: the Micro reports no usable serial number ($found)"
        printf '%s\n' "$found"
    elif [[ -n $ARDUINO_SERIAL ]]; then
        printf '%s\n' "$ARDUINO_SERIAL"
    elif [[ -f $installed ]]; then
        sed -n 's/.*ATTRS{idProduct}=="'"$MICRO_PID"'", ATTRS{serial}=="\([^"]*\)".*/\1/p' "$installed" | head -n1
    fi
}

# The udev rules with the Micro's tty rule pinned to one serial number (when given).
render_udev_rules() {  # render_udev_rules SERIAL OUT
    if [[ -z $1 ]]; then cp "$SRC/systemd/99-$NAME.rules" "$2"; return 0; fi
    sed 's/^\(SUBSYSTEM=="tty", ATTRS{idVendor}=="'"$MICRO_VID"'", ATTRS{idProduct}=="'"$MICRO_PID"'", \)/\1ATTRS{serial}=="'"$1"'", /' \
        "$SRC/systemd/99-$NAME.rules" >"$2"
    grep -q 'ATTRS{serial}=="'"$1"'"' "$2" || die "systemd/99-$NAME.rules: no tty rule for $MICRO_VID:$MICRO_PID to pin"
}

share_etc() { chgrp "$SERVICE_USER" "$ETC" && chmod 2775 "$ETC"; }
reload_udev() {
    "$UDEVADM" control --reload
    "$UDEVADM" trigger --action=change --subsystem-match=tty --subsystem-match=video4linux \
        --subsystem-match=usb
}

set_conf_owner() {
    if ((WITH_USER == 0)); then return 0; fi
    act "chgrp $SERVICE_USER $1" chgrp "$SERVICE_USER" "$1"
}

write_manifest() {
    if ((DRY)); then return 0; fi
    local tmp
    tmp=$(mktemp "$MANIFEST.XXXXXX")
    {
        echo "# gimbal-vbac install manifest: KIND<TAB>SHA256<TAB>PATH (tools/install.sh --uninstall)"
        printf '%s\n' "${NEW_LINES[@]}" | LC_ALL=C sort -t $'\t' -k3,3
    } >"$tmp"
    chmod 0644 "$tmp"
    mv -f "$tmp" "$MANIFEST"
}

# ---------------------------------------------------------------------------------------------
do_install() {
    tmpdir=$(mktemp -d)
    trap 'rm -rf "$tmpdir"' EXIT
    local line kind hash item serial
    # First, so a missing or ambiguous board stops the install before anything changes.
    serial=$(pick_arduino_serial "$UDEV_DIR/99-$NAME.rules")
    # Directories an earlier run created stay ours while they exist.
    for line in "${OLD_LINES[@]}"; do
        IFS=$'\t' read -r kind hash item <<<"$line"
        if [[ $kind == dir && -d $item ]]; then record dir - "$item"; fi
    done

    # The user first: configuration files get its group.
    if ((WITH_USER)); then
        if getent passwd "$SERVICE_USER" >/dev/null; then
            if [[ ${OLD_KIND[$SERVICE_USER]:-} == user ]]; then record user - "$SERVICE_USER"; fi
        else
            act "create system user $SERVICE_USER" useradd --system --user-group \
                --home-dir "/var/lib/$NAME" --no-create-home --shell /usr/sbin/nologin \
                --groups video,dialout "$SERVICE_USER"
            record user - "$SERVICE_USER"
        fi
    fi

    make_dir "$OPT" 0755

    # Configuration: the shipped default with the calibration next to it in /etc/gimbal-vbac.
    # root:gimbal 0660 with the user (the UI writes it; it may hold telemetry.tcp_token).
    if ((WITH_USER)); then CONF_MODE=0660; else CONF_MODE=0644; fi
    make_dir "$ETC" 0755
    if ((WITH_USER)) && [[ $(stat -c %G:%a "$ETC" 2>/dev/null) != "$SERVICE_USER:2775" ]]; then
        # The UI's settings screen replaces config.yaml atomically: it needs to write here.
        act "make $ETC group-writable for $SERVICE_USER" share_etc
    fi
    local calib_name
    calib_name=$(sed -n 's#^  file: \.\./calib/\(.*\.yaml\).*#\1#p' "$SRC/configs/default.yaml")
    [[ -n $calib_name ]] || die "configs/default.yaml: no 'file: ../calib/NAME.yaml' line to rewrite"
    sed 's#^\(  file: \)\.\./calib/#\1#' "$SRC/configs/default.yaml" >"$tmpdir/config.yaml"
    install_conf "$tmpdir/config.yaml" "$ETC/config.yaml"
    install_conf "$SRC/calib/$calib_name" "$ETC/$calib_name"

    # Application: a venv with the package (not editable: /opt stands alone).
    if ((WITH_VENV)); then
        if [[ ! -x $VENV/bin/python ]]; then
            act "create venv $VENV" "$PYTHON" -m venv "$VENV"
        fi
        act "pip install $SRC into $VENV" "$VENV/bin/pip" install --quiet --upgrade "$SRC"
        record tree - "$VENV"
        make_dir "$(dirname "$BIN_LINK")" 0755
        if [[ $(readlink "$BIN_LINK" 2>/dev/null) != "/opt/$NAME/venv/bin/$NAME" ]]; then
            act "link $BIN_LINK" ln -sfn "/opt/$NAME/venv/bin/$NAME" "$BIN_LINK"
        fi
        record link - "$BIN_LINK"
    else
        say "note: --no-venv: not creating $VENV"
        # Keep a venv an earlier run installed listed, so --uninstall still removes it.
        if [[ ${OLD_KIND[$VENV]:-} == tree ]]; then record tree - "$VENV"; fi
        if [[ ${OLD_KIND[$BIN_LINK]:-} == link ]]; then record link - "$BIN_LINK"; fi
    fi
    install_file "$SRC/docs/deploy.md" "$OPT/docs/deploy.md" 0644
    install_file "$SRC/docs/config.md" "$OPT/docs/config.md" 0644

    # systemd units and udev rules.
    local unit
    for unit in "${UNITS[@]}"; do
        install_file "$SRC/systemd/$unit" "$UNIT_DIR/$unit" 0644
    done
    render_udev_rules "$serial" "$tmpdir/99-$NAME.rules"
    if [[ -n $serial ]]; then
        say "udev: /dev/gimbal-arduino is the Arduino Micro with serial number $serial"
    else
        say "note: udev: any Arduino Micro becomes /dev/gimbal-arduino (pin yours: --arduino-serial SERIAL or auto)"
    fi
    install_file "$tmpdir/99-$NAME.rules" "$UDEV_DIR/99-$NAME.rules" 0644

    if ((${#SCTL[@]})); then
        if ((SYSTEMD_RUNNING)); then act "systemctl daemon-reload" "${SCTL[@]}" daemon-reload; fi
        act "enable ${UNITS[*]}" "${SCTL[@]}" enable --quiet "${UNITS[@]}"
        for unit in "${UNITS[@]}"; do record enabled - "$unit"; done
        # The UI owns tty1: keep the login prompt off it (undone by --uninstall).
        if [[ ${OLD_KIND[$CONSOLE_GETTY]:-} == masked ]]; then
            record masked - "$CONSOLE_GETTY"
        elif [[ $("${SCTL[@]}" is-enabled "$CONSOLE_GETTY" 2>/dev/null || true) != masked ]]; then
            act "mask $CONSOLE_GETTY (the UI takes tty1)" "${SCTL[@]}" mask --quiet "$CONSOLE_GETTY"
            record masked - "$CONSOLE_GETTY"
        fi
        if ((SYSTEMD_RUNNING == 0)); then say "note: systemd is not running here: units enabled, not started"; fi
    else
        say "note: systemctl not found: units installed but not enabled (run: systemctl enable ${UNITS[*]})"
    fi
    if [[ -n $PREFIX ]]; then
        say "note: --prefix mode: udev rules not reloaded"
    elif [[ -n $UDEVADM ]]; then
        act "reload udev rules" reload_udev
    else
        say "note: udevadm not found: udev rules take effect at the next boot"
    fi

    write_manifest
    if ((DRY)); then say "dry run: nothing changed"; return 0; fi
    say "installed. Start: systemctl start ${UNITS[0]} (and ${UNITS[1]} for the touchscreen UI), or reboot"
    say "logs: journalctl -u ${UNITS[0]} -f"
}

# ---------------------------------------------------------------------------------------------
do_uninstall() {
    [[ -f $MANIFEST ]] || die "no manifest at $MANIFEST: nothing installed by this script"
    local i line kind hash item kept=0
    # 1. Services: stop and disable before their files go.
    for ((i = ${#OLD_LINES[@]} - 1; i >= 0; i--)); do
        IFS=$'\t' read -r kind hash item <<<"${OLD_LINES[i]}"
        if [[ $kind != enabled && $kind != masked ]]; then continue; fi
        if ((${#SCTL[@]} == 0)); then
            say "note: systemctl not found: cannot undo '$kind $item'"
        elif [[ $kind == masked ]]; then
            act "unmask $item" "${SCTL[@]}" unmask --quiet "$item"
        elif ((SYSTEMD_RUNNING)); then
            act "stop and disable $item" "${SCTL[@]}" disable --now --quiet "$item"
        else
            act "disable $item" "${SCTL[@]}" disable --quiet "$item"
        fi
    done
    # 2. Files, links, the venv: a file is removed only if it is still as installed.
    for ((i = ${#OLD_LINES[@]} - 1; i >= 0; i--)); do
        IFS=$'\t' read -r kind hash item <<<"${OLD_LINES[i]}"
        case $kind in
            file|conf)
                if [[ ! -e $item ]]; then
                    :
                elif [[ $(sha "$item") == "$hash" ]]; then
                    act "remove $item" rm -f "$item"
                else
                    say "kept $item (changed since it was installed)"
                    kept=1
                fi ;;
            link)
                if [[ -L $item ]]; then act "remove $item" rm -f "$item"; fi ;;
            tree)
                if [[ -d $item ]]; then act "remove $item" rm -rf "$item"; fi ;;
            user)
                say "note: kept system user $item (it may own files in /var/lib/$NAME); remove with: userdel $item" ;;
        esac
    done
    if ((SYSTEMD_RUNNING)); then act "systemctl daemon-reload" "${SCTL[@]}" daemon-reload; fi
    if [[ -z $PREFIX && -n $UDEVADM ]]; then act "reload udev rules" "$UDEVADM" control --reload; fi
    if ((DRY)); then
        act "remove $MANIFEST and the directories it lists, where empty" true
        say "dry run: nothing changed"
        return 0
    fi
    rm -f "$MANIFEST"
    # 3. Directories we created, children before parents (reverse sort), where empty.
    local dirs=()
    for line in "${OLD_LINES[@]}"; do
        IFS=$'\t' read -r kind hash item <<<"$line"
        if [[ $kind == dir ]]; then dirs+=("$item"); fi
    done
    while IFS= read -r item; do
        if [[ -z $item || ! -d $item ]]; then continue; fi
        if [[ -z $(ls -A "$item") ]]; then
            act "remove directory $item" rmdir "$item"
        else
            say "kept $item (not empty)"
        fi
    done < <(if ((${#dirs[@]})); then printf '%s\n' "${dirs[@]}" | LC_ALL=C sort -r; fi)
    if ((kept)); then say "uninstalled; the changed files above were kept"; else say "uninstalled"; fi
}

if ((UNINSTALL)); then do_uninstall; else do_install; fi
