#!/usr/bin/env bash
# Remove what tools/install.sh installed: `sudo make uninstall` or `sudo tools/uninstall.sh`.
#
# Stops and disables sonotrackd, removes the unit, the udev rule and /opt/sonotrack. The
# configuration (/etc/sonotrack), recordings (/var/lib/sonotrack), feature logs
# (/var/log/sonotrack) and the user "sonotrack" are kept, unless --purge.
#
# Options:
#   --purge      also remove the configuration, recordings, logs and the user
#   -h, --help   this text
# Environment: DESTDIR, PREFIX, CONFDIR, UNITDIR, UDEVDIR as for install.sh.
set -euo pipefail

PREFIX=${PREFIX:-/opt/sonotrack}
CONFDIR=${CONFDIR:-/etc/sonotrack}
UNITDIR=${UNITDIR:-/etc/systemd/system}
UDEVDIR=${UDEVDIR:-/etc/udev/rules.d}
DESTDIR=${DESTDIR:-}
SERVICE_USER=sonotrack
STATE_DIR=/var/lib/sonotrack
LOG_DIR=/var/log/sonotrack

purge=0
for arg in "$@"; do
  case "$arg" in
    --purge) purge=1 ;;
    -h|--help) sed -n '2,/^set -euo/p' "$0" | sed '$d; s/^# \{0,1\}//'; exit 0 ;;
    *) echo "uninstall.sh: unknown option: $arg (try --help)" >&2; exit 2 ;;
  esac
done

say() { printf 'uninstall: %s\n' "$*"; }
die() { printf 'uninstall.sh: error: %s\n' "$*" >&2; exit 2; }
dest() { printf '%s%s' "$DESTDIR" "$1"; }

if [ -z "$DESTDIR" ] && [ "$(id -u)" -ne 0 ]; then
  die "must run as root (sudo make uninstall), or use DESTDIR=..."
fi
live=0
[ -z "$DESTDIR" ] && live=1

case "$PREFIX" in
  /|/usr|/usr/local|/opt|/etc|"") die "PREFIX=$PREFIX: refusing to remove that" ;;
esac

if [ "$live" = 1 ] && [ -d /run/systemd/system ]; then
  systemctl disable --now sonotrackd.service 2>/dev/null || true
  say "sonotrackd stopped and disabled"
fi
rm -f "$(dest "$UNITDIR")/sonotrackd.service" "$(dest "$UDEVDIR")/99-sonotrack.rules"
rm -rf "$(dest "$UNITDIR")/sonotrackd.service.d"
say "removed the unit and the udev rule"
if [ "$live" = 1 ]; then
  [ -d /run/systemd/system ] && systemctl daemon-reload
  command -v udevadm >/dev/null && udevadm control --reload 2>/dev/null || true
fi
rm -rf "$(dest "$PREFIX")"
say "removed $(dest "$PREFIX")"

if [ "$purge" = 1 ]; then
  rm -rf "$(dest "$CONFDIR")" "$(dest "$STATE_DIR")" "$(dest "$LOG_DIR")"
  say "removed $(dest "$CONFDIR"), $(dest "$STATE_DIR") and $(dest "$LOG_DIR")"
  if [ "$live" = 1 ] && getent passwd "$SERVICE_USER" >/dev/null; then
    userdel "$SERVICE_USER" 2>/dev/null || say "could not remove user $SERVICE_USER"
    getent group "$SERVICE_USER" >/dev/null && groupdel "$SERVICE_USER" 2>/dev/null || true
    say "removed user $SERVICE_USER"
  fi
else
  say "kept $(dest "$CONFDIR"), $(dest "$STATE_DIR"), $(dest "$LOG_DIR") and user $SERVICE_USER (--purge removes them)"
fi
say "done"
