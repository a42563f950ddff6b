#!/usr/bin/env bash
# Remove what deploy/install.sh installed: stops and disables the service, removes the unit, the venv under
# /opt/shsts-rt and the link /usr/local/bin/shsts-rt. Keeps /etc/shsts-rt (configuration) and
# /var/lib/shsts-rt (setpoints, historian) and the user unless --purge is given.
#
#   sudo deploy/uninstall.sh [--purge] [--root DIR]
#
# Options:
#   --purge       also remove /etc/shsts-rt, /var/lib/shsts-rt and the user and group shsts-rt
#   --root DIR    uninstall from below DIR (also: DESTDIR=DIR); no systemctl, no user changes
#   -h, --help    this text
set -euo pipefail

ROOT="${DESTDIR:-}"
PURGE=0
NAME=shsts-rt
die() { echo "uninstall.sh: $*" >&2; exit 1; }

while [ $# -gt 0 ]; do
  case "$1" in
    --purge) PURGE=1; shift ;;
    --root) [ $# -ge 2 ] || die "--root needs a folder"; ROOT="$2"; shift 2 ;;
    --root=*) ROOT="${1#--root=}"; shift ;;
    -h|--help) sed -n '2,/^set -euo/p' "$0" | sed '$d; s/^# \{0,1\}//'; exit 0 ;;
    *) die "unknown option $1 (see --help)" ;;
  esac
done
ROOT="${ROOT%/}"
SYSTEM=1
[ -n "$ROOT" ] && SYSTEM=0
if [ "$SYSTEM" = 1 ] && [ "$(id -u)" != 0 ]; then
  die "run as root (sudo $0), or give --root DIR"
fi

if [ "$SYSTEM" = 1 ] && command -v systemctl >/dev/null 2>&1 && [ -d /run/systemd/system ]; then
  systemctl disable --now --quiet "$NAME.service" 2>/dev/null || true
fi
rm -f "$ROOT/etc/systemd/system/$NAME.service"
[ "$SYSTEM" = 1 ] && command -v systemctl >/dev/null 2>&1 && [ -d /run/systemd/system ] && systemctl daemon-reload
if [ -L "$ROOT/usr/local/bin/shsts-rt" ]; then rm -f "$ROOT/usr/local/bin/shsts-rt"; fi
rm -rf "$ROOT/opt/$NAME"
echo "removed the unit, /opt/$NAME and /usr/local/bin/shsts-rt"

if [ "$PURGE" = 1 ]; then
  rm -rf "$ROOT/etc/$NAME" "$ROOT/var/lib/$NAME"
  if [ "$SYSTEM" = 1 ]; then
    id -u "$NAME" >/dev/null 2>&1 && userdel "$NAME"
    getent group "$NAME" >/dev/null && groupdel "$NAME"
  fi
  echo "purged /etc/$NAME, /var/lib/$NAME and the user $NAME"
else
  echo "kept /etc/$NAME (configuration) and /var/lib/$NAME (setpoints, historian); --purge removes them"
fi
