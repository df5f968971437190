#!/usr/bin/env bash
# Install (or update) the UAM companion on a Raspberry Pi running Raspberry Pi OS (Bookworm or later).
#
#   sudo deploy/install.sh                 install / update from this repository
#   deploy/install.sh --dry-run            print every action without doing any (no root needed)
#   sudo deploy/install.sh --uninstall     remove the service and /opt/uam; keeps /etc/uam and the flight logs
#
# Idempotent: running it again updates the package in the venv, keeps an existing /etc/uam/companion.yaml,
# rewrites no file whose content is already right and adds nothing that is already there. See deploy/README.md.
set -euo pipefail

usage() {
    cat <<'EOF'
usage: install.sh [--dry-run] [--with-pca9685] [--root DIR] [--skip-venv] [--src DIR] [--uninstall]

  --dry-run        print the actions without doing them (runs as any user)
  --with-pca9685   also install smbus2 into the venv (automatic when the config's servo.backend is pca9685)
  --root DIR       stage every file under DIR instead of / (user, group and systemctl steps are skipped);
                   --prefix DIR is the same
  --skip-venv      lay down the files only: the venv and pip steps are printed, not run (staging, tests)
  --src DIR        the repository to install (default: the one this script is in)
  --uninstall      stop and remove the service, the venv and /opt/uam; keep /etc/uam (the config), the
                   flight logs in /var/lib/uam and the boot-config lines
EOF
}

DRY_RUN=0
WITH_PCA9685=0
SKIP_VENV=0
UNINSTALL=0
PREFIX=""
SRC_DIR="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"

while [[ $# -gt 0 ]]; do
    case "$1" in
        --dry-run) DRY_RUN=1 ;;
        --with-pca9685) WITH_PCA9685=1 ;;
        --prefix | --root) PREFIX="${2:?$1 needs a directory}"; shift ;;
        --prefix=* | --root=*) PREFIX="${1#*=}" ;;
        --skip-venv) SKIP_VENV=1 ;;
        --uninstall) UNINSTALL=1 ;;
        --src) SRC_DIR="${2:?--src needs a directory}"; shift ;;
        --src=*) SRC_DIR="${1#--src=}" ;;
        -h | --help) usage; exit 0 ;;
        *) echo "install.sh: unknown option: $1" >&2; usage >&2; exit 2 ;;
    esac
    shift
done
PREFIX="${PREFIX%/}"

if [[ $DRY_RUN -eq 0 && $EUID -ne 0 ]]; then
    echo "install.sh: must run as root (sudo $0), or with --dry-run to see what it would do" >&2
    exit 1
fi
if [[ ! -f "$SRC_DIR/pyproject.toml" || ! -f "$SRC_DIR/deploy/uam-companion.service" ]]; then
    echo "install.sh: $SRC_DIR is not the uam repository (no pyproject.toml / deploy/uam-companion.service)" >&2
    exit 1
fi

UAM_USER=uam
UAM_GROUPS=(dialout i2c gpio)
UNIT=uam-companion.service
OPT_DIR="$PREFIX/opt/uam"
VENV="$OPT_DIR/venv"
ETC_DIR="$PREFIX/etc/uam"
CONFIG="$ETC_DIR/companion.yaml"
UNIT_DIR="$PREFIX/etc/systemd/system"
SYSTEM=1 # act on this machine's users and systemd; 0 when staging under --prefix
[[ -n "$PREFIX" ]] && SYSTEM=0
REBOOT_NEEDED=0

step() { printf '\n==> %s\n' "$*"; }
note() { printf '    %s\n' "$*"; }
# Print a command, then run it unless this is a dry run.
run() {
    printf '  +'
    printf ' %q' "$@"
    printf '\n'
    if [[ $DRY_RUN -eq 0 ]]; then
        "$@"
    fi
}
# Run a Python/pip command unless this is a dry run or --skip-venv (printed either way).
run_venv() {
    if [[ $SKIP_VENV -eq 1 ]]; then
        printf '  + (skipped: --skip-venv)'
        printf ' %q' "$@"
        printf '\n'
    else
        run "$@"
    fi
}
# Install a file only when its content or mode differs (install -C): a second run rewrites nothing.
put() { run install -C "$@"; }
append_line() { # append_line LINE FILE
    printf '  + append %q to %s\n' "$1" "$2"
    if [[ $DRY_RUN -eq 0 ]]; then
        printf '%s\n' "$1" >>"$2"
    fi
}

[[ $DRY_RUN -eq 1 ]] && echo "install.sh: dry run, nothing is changed"

if [[ $UNINSTALL -eq 1 ]]; then
    echo "install.sh: uninstalling from ${PREFIX:-/}"
    step "1/3 service $UNIT"
    if [[ $SYSTEM -eq 1 ]] && systemctl list-unit-files "$UNIT" 2>/dev/null | grep -q "^$UNIT"; then
        run systemctl disable --now "$UNIT"
    fi
    if [[ -e "$UNIT_DIR/$UNIT" ]]; then
        run rm -f "$UNIT_DIR/$UNIT"
        [[ $SYSTEM -eq 1 ]] && run systemctl daemon-reload
    else
        note "no $UNIT_DIR/$UNIT"
    fi
    step "2/3 $OPT_DIR (venv, README, parameter files)"
    if [[ -e "$OPT_DIR" ]]; then
        run rm -rf "$OPT_DIR"
    else
        note "no $OPT_DIR"
    fi
    step "3/3 kept"
    note "$ETC_DIR (the config), $PREFIX/var/lib/uam (the flight logs), the user $UAM_USER and the boot-config lines"
    note "remove them by hand if they are no longer wanted"
    exit 0
fi

echo "install.sh: installing $SRC_DIR to ${PREFIX:-/}"

# servo.backend of the config in place (or of the example a first install copies): what the boot config and the
# venv need for it
servo_backend() { # servo_backend FILE: the value of servo.backend, or nothing
    awk '/^servo:/ {in_servo = 1; next} /^[^ #]/ {in_servo = 0}
         in_servo && $1 == "backend:" {print $2; exit}' "$1"
}
CONFIG_FOR_BACKEND="$CONFIG"
[[ -f "$CONFIG_FOR_BACKEND" ]] || CONFIG_FOR_BACKEND="$SRC_DIR/deploy/companion.yaml"
SERVO_BACKEND="$( [[ -f "$CONFIG_FOR_BACKEND" ]] && servo_backend "$CONFIG_FOR_BACKEND" || true)"
SERVO_BACKEND="${SERVO_BACKEND:-mavlink}"
[[ "$SERVO_BACKEND" == pca9685 ]] && WITH_PCA9685=1
note "servo.backend: $SERVO_BACKEND (from $CONFIG_FOR_BACKEND)"

step "1/7 Python with venv support"
if python3 -c 'import ensurepip, venv' 2>/dev/null; then
    note "python3 $(python3 -c 'import sys; print(sys.version.split()[0])') has venv and ensurepip"
elif [[ $SYSTEM -eq 1 ]] && command -v apt-get >/dev/null; then
    run apt-get install -y python3-venv python3-pip
else
    note "python3 lacks venv/ensurepip: install python3-venv"
    [[ $DRY_RUN -eq 1 ]] || exit 1
fi

step "2/7 service user '$UAM_USER' (groups: ${UAM_GROUPS[*]})"
if [[ $SYSTEM -eq 0 ]]; then
    note "skipped under --prefix: useradd --system --user-group --home-dir /var/lib/uam $UAM_USER"
else
    if id -u "$UAM_USER" >/dev/null 2>&1; then
        note "user $UAM_USER exists"
    else
        run useradd --system --user-group --home-dir /var/lib/uam --no-create-home \
            --shell /usr/sbin/nologin --comment "UAM companion" "$UAM_USER"
    fi
    for group in "${UAM_GROUPS[@]}"; do
        if ! getent group "$group" >/dev/null; then
            note "group $group does not exist on this system (not Raspberry Pi OS?): skipped"
        elif id -nG "$UAM_USER" 2>/dev/null | tr ' ' '\n' | grep -qx "$group"; then
            note "$UAM_USER is in $group"
        else
            run usermod --append --groups "$group" "$UAM_USER"
        fi
    done
fi

step "3/7 venv $VENV with the uam package"
run install -d -m 0755 "$OPT_DIR"
if [[ -x "$VENV/bin/python" ]]; then
    note "venv exists: updating the package in it"
else
    run_venv python3 -m venv "$VENV"
fi
run_venv "$VENV/bin/pip" install --upgrade pip
# What `uam fly` needs: the package with pyproject.toml's dependencies and no extras (its desktop extra, MAVSDK for
# the rehearsal and matplotlib for the plots, stays on the desktop). Not editable: the service runs what was
# installed, whatever later happens to this checkout. Eager: an update brings the dependencies up to date too.
# UAM_BUILD_KERNEL=0: the simulator's optional compiled kernel (setup.py) is not built here (the Pi flies, it does
# not simulate), so nothing compiles on the Pi.
run_venv env UAM_BUILD_KERNEL=0 "$VENV/bin/pip" install --upgrade --upgrade-strategy eager "$SRC_DIR"
if [[ $WITH_PCA9685 -eq 1 ]]; then
    run_venv "$VENV/bin/pip" install --upgrade smbus2
fi
put -m 0644 "$SRC_DIR/deploy/README.md" "$OPT_DIR/README.md"
# the flight controller's setup, read back by `uam fly --check --autopilot`
put -m 0644 "$SRC_DIR/deploy/ardupilot.param" "$SRC_DIR/deploy/px4.params" "$OPT_DIR/"
run_venv "$VENV/bin/uam" --version

step "4/7 configuration $CONFIG"
owner=()
[[ $SYSTEM -eq 1 ]] && owner=(-o root -g "$UAM_USER")
run install -d -m 0750 "${owner[@]}" "$ETC_DIR"
if [[ -f "$CONFIG" ]]; then
    note "$CONFIG exists: kept as it is (compare with $SRC_DIR/deploy/companion.yaml after an update)"
elif [[ -f "$SRC_DIR/deploy/companion.yaml" ]]; then
    put -m 0640 "${owner[@]}" "$SRC_DIR/deploy/companion.yaml" "$CONFIG"
    note "edit it for this vehicle before the first flight"
else
    note "the example config $SRC_DIR/deploy/companion.yaml is missing from this checkout"
    [[ $DRY_RUN -eq 1 ]] || exit 1
fi

step "5/7 systemd unit $UNIT"
run install -d -m 0755 "$UNIT_DIR"
put -m 0644 "$SRC_DIR/deploy/$UNIT" "$UNIT_DIR/$UNIT"
if [[ $SYSTEM -eq 1 ]]; then
    run systemctl daemon-reload
    run systemctl enable "$UNIT"
    note "enabled: starts at the next boot; start it now with: sudo systemctl start $UNIT"
else
    note "skipped under --prefix: systemctl daemon-reload; systemctl enable $UNIT"
fi

step "6/7 boot config: the Pi's UART to the flight controller (/dev/ttyAMA0), and servo.backend $SERVO_BACKEND"
BOOT_LINES=(enable_uart=1 dtoverlay=disable-bt)
case "$SERVO_BACKEND" in
    pca9685) BOOT_LINES+=(dtparam=i2c_arm=on) ;;       # the PCA9685 board on I2C1 (pins 3, 5)
    gpio) BOOT_LINES+=(dtoverlay=pwm,pin=18,func=2) ;;  # hardware PWM on GPIO18 (pin 12): /sys/class/pwm/pwmchip0
esac
BOOT_CONFIG=""
for candidate in "$PREFIX/boot/firmware/config.txt" "$PREFIX/boot/config.txt"; do
    if [[ -f "$candidate" ]]; then
        BOOT_CONFIG="$candidate"
        break
    fi
done
if [[ -z "$BOOT_CONFIG" ]]; then
    note "no /boot/firmware/config.txt or /boot/config.txt: not a Raspberry Pi? Enable the UART by hand"
    note "(raspi-config > Interface Options > Serial Port, or enable_uart=1 and dtoverlay=disable-bt in config.txt)"
else
    missing=()
    for line in "${BOOT_LINES[@]}"; do
        if grep -qxF "$line" "$BOOT_CONFIG"; then
            note "$BOOT_CONFIG has $line"
        else
            missing+=("$line")
        fi
    done
    if [[ ${#missing[@]} -gt 0 ]]; then
        # [all]: the lines must not end up inside a model-specific section such as [pi5] or [cm4]
        append_line "[all]" "$BOOT_CONFIG"
        for line in "${missing[@]}"; do
            append_line "$line" "$BOOT_CONFIG"
        done
        REBOOT_NEEDED=1
        note "enable_uart=1 turns the UART on; dtoverlay=disable-bt gives the PL011 (/dev/ttyAMA0) to the header"
        note "pins 8/10 instead of Bluetooth; dtparam=i2c_arm=on / dtoverlay=pwm: the servo backend's bus"
    fi
    if [[ "$SERVO_BACKEND" == pca9685 ]]; then
        MODULES="$PREFIX/etc/modules"  # /dev/i2c-1 for smbus2 (raspi-config adds the same line)
        if [[ -f "$MODULES" ]] && grep -qxF i2c-dev "$MODULES"; then
            note "$MODULES has i2c-dev"
        else
            [[ -d "$(dirname "$MODULES")" ]] || run install -d -m 0755 "$(dirname "$MODULES")"
            append_line i2c-dev "$MODULES"
            REBOOT_NEEDED=1
        fi
    fi
    if [[ $SYSTEM -eq 1 ]] && systemctl list-unit-files hciuart.service 2>/dev/null | grep -q '^hciuart'; then
        run systemctl disable hciuart.service  # it would try to talk to the modem on that UART
    fi
    CMDLINE="$(dirname "$BOOT_CONFIG")/cmdline.txt"
    if [[ -f "$CMDLINE" ]] && grep -Eq 'console=(serial0|ttyAMA0|ttyS0)' "$CMDLINE"; then
        note "WARNING: $CMDLINE puts a login console on the UART; turn it off with"
        note "  sudo raspi-config  > Interface Options > Serial Port > login shell: No, serial hardware: Yes"
        note "(or: sudo raspi-config nonint do_serial_cons 1), then reboot"
        REBOOT_NEEDED=1
    fi
fi

step "7/7 done"
[[ $REBOOT_NEEDED -eq 1 ]] && note "reboot for the UART / I2C / PWM settings to take effect: sudo reboot"
note "wiring and flight-controller parameters: $OPT_DIR/README.md"
note "status: systemctl status $UNIT    logs: journalctl -u $UNIT -f"
[[ $DRY_RUN -eq 1 ]] && note "dry run: nothing was changed"
exit 0
