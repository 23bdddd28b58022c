#!/usr/bin/env bash
# Install sonotrack as a hardened systemd service (see README, "Status page, recording and
# installation"). Run as root from the repository: `sudo make install` or `sudo tools/install.sh`.
#
#   /opt/sonotrack/venv                     virtual environment with sonotrackd (from this tree)
#   /opt/sonotrack/README.md, default.toml  documentation and the reference configuration
#   /etc/sonotrack/sonotrack.toml           the configuration (kept if it exists): the V4L2
#                                           grabber /dev/sonotrack/grabber as the source
#   /etc/systemd/system/sonotrackd.service  the unit
#   /etc/udev/rules.d/99-sonotrack.rules    stable names /dev/sonotrack/grabber, .../serial
#   user and group "sonotrack" (groups video, dialout)
#
# Options:
#   --no-start     install and enable, but do not (re)start the service now
#   --no-venv      do not build the virtual environment (staging/packaging; see DESTDIR)
#   -h, --help     this text
# Environment:
#   PYTHON=python3.11      interpreter for the virtual environment (3.11 or newer; default
#                          /usr/bin/python3). Not one under /root or /home: the service user
#                          cannot read those (and ProtectHome=yes hides them)
#   PIP_ARGS="..."         extra pip arguments, e.g. "--no-index --find-links /media/wheels"
#                          for an offline cart
#   DESTDIR=/tmp/stage     stage every file under this root; creates no user and touches no
#                          running system (no systemctl, no udevadm, no chown)
#   PREFIX, CONFDIR, UNITDIR, UDEVDIR   override the paths above
set -euo pipefail

PREFIX=${PREFIX:-/opt/sonotrack}
CONFDIR=${CONFDIR:-/etc/sonotrack}
UNITDIR=${UNITDIR:-/etc/systemd/system}
UDEVDIR=${UDEVDIR:-/etc/udev/rules.d}
if [ -z "${PYTHON:-}" ]; then
  PYTHON=python3
  [ -x /usr/bin/python3 ] && PYTHON=/usr/bin/python3  # the system's: visible to the service
fi
PIP_ARGS=${PIP_ARGS:-}
DESTDIR=${DESTDIR:-}
SERVICE_USER=sonotrack
STATE_DIR=/var/lib/sonotrack
LOG_DIR=/var/log/sonotrack

start=1
build_venv=1
for arg in "$@"; do
  case "$arg" in
    --no-start) start=0 ;;
    --no-venv) build_venv=0 ;;
    -h|--help) sed -n '2,/^set -euo/p' "$0" | sed '$d; s/^# \{0,1\}//'; exit 0 ;;
    *) echo "install.sh: unknown option: $arg (try --help)" >&2; exit 2 ;;
  esac
done

say() { printf 'install: %s\n' "$*"; }
die() { printf 'install.sh: error: %s\n' "$*" >&2; exit 2; }

repo=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
[ -f "$repo/pyproject.toml" ] && [ -f "$repo/systemd/sonotrackd.service" ] \
  || die "$repo does not look like the sonotrack repository"
if [ -z "$DESTDIR" ] && [ "$(id -u)" -ne 0 ]; then
  die "must run as root (sudo make install), or stage with DESTDIR=..."
fi
live=0
[ -z "$DESTDIR" ] && live=1

venv="$PREFIX/venv"
dest() { printf '%s%s' "$DESTDIR" "$1"; }

# --- 0. checks first: fail before anything is changed
command -v "$PYTHON" >/dev/null || die "PYTHON=$PYTHON: not found"
"$PYTHON" -c 'import sys; sys.exit(sys.version_info < (3, 11))' \
  || die "$PYTHON is older than Python 3.11 (set PYTHON=python3.11)"
if [ "$build_venv" = 1 ]; then
  base=$("$PYTHON" -c 'import os, sys; print(os.path.realpath(sys.base_prefix))')
  case "$base/" in
    /root/*|/home/*|/run/user/*)
      die "PYTHON=$PYTHON lives in $base, which the service cannot see (ProtectHome=yes, and the user sonotrack may not read it): use a system Python, e.g. PYTHON=/usr/bin/python3" ;;
  esac
  "$PYTHON" -c 'import venv, ensurepip' 2>/dev/null \
    || die "$PYTHON cannot make virtual environments (Debian: apt-get install python3-venv)"
fi

# --- 1. the service user
if [ "$live" = 1 ]; then
  if ! getent passwd "$SERVICE_USER" >/dev/null; then
    groups=()
    for g in video dialout; do getent group "$g" >/dev/null && groups+=("$g"); done
    useradd --system --user-group --home-dir "$STATE_DIR" --no-create-home \
      --shell /usr/sbin/nologin --comment "sonotrack daemon" \
      ${groups[@]:+--groups "$(IFS=,; echo "${groups[*]}")"} "$SERVICE_USER"
    say "created system user $SERVICE_USER (groups: ${groups[*]:-none})"
  else
    for g in video dialout; do
      getent group "$g" >/dev/null && usermod -a -G "$g" "$SERVICE_USER"
    done
    say "system user $SERVICE_USER exists"
  fi
fi

# --- 2. the virtual environment
if [ "$build_venv" = 1 ]; then
  mkdir -p "$(dest "$PREFIX")"
  if [ ! -x "$(dest "$venv")/bin/python" ]; then
    "$PYTHON" -m venv "$(dest "$venv")"
    say "created virtual environment $(dest "$venv")"
  fi
  # shellcheck disable=SC2086  # PIP_ARGS is a list of words on purpose
  "$(dest "$venv")/bin/python" -m pip install --quiet $PIP_ARGS --upgrade "$repo" \
    || die "pip could not install $repo into $(dest "$venv") (offline? set PIP_ARGS)"
  say "installed sonotrack $("$(dest "$venv")/bin/sonotrackd" --version | awk '{print $2}') into $(dest "$venv")"
  py="$(dest "$venv")/bin/python"
else
  say "virtual environment not built (--no-venv)"
  py="$PYTHON"
fi
install -d -m 0755 "$(dest "$PREFIX")"
install -m 0644 "$repo/README.md" "$(dest "$PREFIX")/README.md"
install -m 0644 "$repo/config/default.toml" "$(dest "$PREFIX")/default.toml"

# --- 3. the configuration: the defaults, with the cart's paths and device names
conf="$(dest "$CONFDIR")/sonotrack.toml"
install -d -m 0750 "$(dest "$CONFDIR")"
if [ -e "$conf" ]; then
  say "keeping the existing configuration $conf"
else
  "$py" - "$repo/config/default.toml" "$conf.new" "$STATE_DIR" "$LOG_DIR" <<'EOF'
import sys
import tomlkit

src, out, state_dir, log_dir = sys.argv[1:5]
text = open(src, encoding="utf-8").read()
lines = text.splitlines(keepends=True)
while lines and lines[0].startswith("#"):  # the repository's header does not apply here
    lines.pop(0)
doc = tomlkit.parse("".join(lines))
doc["feature_log"]["directory"] = f"{log_dir}/features"
doc["record"]["directory"] = f"{state_dir}/recordings"
doc["source"]["kind"] = "v4l2"  # the cart's grabber, never the phantom by default
doc["source"]["allow_simulated"] = False
doc["source"]["v4l2"]["device"] = "/dev/sonotrack/grabber"
doc["modbus"]["rtu"]["port"] = "/dev/sonotrack/serial"
head = (
    "# sonotrack configuration of this cart (installed by tools/install.sh from the defaults).\n"
    "# Reference: /opt/sonotrack/default.toml and README.md. After an edit:\n"
    "#   sonotrackd check-config /etc/sonotrack/sonotrack.toml && systemctl reload sonotrackd\n"
)
with open(out, "w", encoding="utf-8") as f:
    f.write(head + tomlkit.dumps(doc))
EOF
  chmod 0640 "$conf.new"
  mv "$conf.new" "$conf"
  say "wrote the configuration $conf"
fi
if [ "$build_venv" = 1 ]; then
  # as the service checks it (SONOTRACK_INSTALLED=1: a kept phantom configuration is refused)
  SONOTRACK_INSTALLED=1 "$(dest "$venv")/bin/sonotrackd" check-config "$conf" >/dev/null \
    || die "the configuration $conf is not valid (see above); fix it and run again"
fi
if [ "$live" = 1 ]; then
  chown root:"$SERVICE_USER" "$(dest "$CONFDIR")" "$conf"
fi

# --- 4. the unit and the udev rule (paths substituted when not the defaults)
install -d -m 0755 "$(dest "$UNITDIR")" "$(dest "$UDEVDIR")"
sed -e "s#/opt/sonotrack#$PREFIX#g" -e "s#/etc/sonotrack/#$CONFDIR/#g" \
  "$repo/systemd/sonotrackd.service" > "$(dest "$UNITDIR")/sonotrackd.service.new"
chmod 0644 "$(dest "$UNITDIR")/sonotrackd.service.new"
mv "$(dest "$UNITDIR")/sonotrackd.service.new" "$(dest "$UNITDIR")/sonotrackd.service"
install -m 0644 "$repo/systemd/99-sonotrack.rules" "$(dest "$UDEVDIR")/99-sonotrack.rules"
say "installed $(dest "$UNITDIR")/sonotrackd.service and $(dest "$UDEVDIR")/99-sonotrack.rules"

# --- 5. tell the running system
if [ "$live" = 1 ]; then
  if command -v udevadm >/dev/null && udevadm control --reload 2>/dev/null; then
    udevadm trigger --action=add --subsystem-match=video4linux --subsystem-match=tty \
      --subsystem-match=usb || true
    say "udev rules reloaded"
  else
    say "udev is not running here: the rule applies from the next boot"
  fi
  if [ -d /run/systemd/system ]; then
    systemctl daemon-reload
    systemctl enable sonotrackd.service
    if [ "$start" = 1 ]; then
      systemctl restart sonotrackd.service
      say "sonotrackd enabled and started: systemctl status sonotrackd, journalctl -u sonotrackd"
    else
      say "sonotrackd enabled (not started: --no-start)"
    fi
  else
    say "systemd is not running here: enable with 'systemctl enable --now sonotrackd' on the cart"
  fi
fi
say "done"
