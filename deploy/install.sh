#!/usr/bin/env bash
# Install (or upgrade) shsts-rt as a systemd service. Idempotent: run it again to upgrade; it never
# overwrites the configuration in /etc/shsts-rt or the state in /var/lib/shsts-rt.
#
#   sudo deploy/install.sh                 # from a clone of the repository
#   sudo deploy/install.sh --source shsts_rt-0.1.0-py3-none-any.whl
#
# What it does:
#   1. the system user and group shsts-rt (operators who may use `shsts-rt set/status` join the group)
#   2. a venv under /opt/shsts-rt/.venv with shsts-rt installed into it (not editable)
#   3. /etc/shsts-rt/*.yaml from the packaged defaults (`shsts-rt init-config`; existing files are kept)
#   4. the unit /etc/systemd/system/shsts-rt.service, checked with `systemd-analyze verify`
#   5. the link /usr/local/bin/shsts-rt, so `shsts-rt status` works for operators
#   6. systemctl daemon-reload + enable (not start: set the PLC address first; see the last lines)
#
# Options:
#   --root DIR      install below DIR instead of / (also: DESTDIR=DIR); no user, no chown, no systemctl.
#                   For tests and image builds: the unit and the link still name /opt/shsts-rt.
#   --source PATH   a wheel or a source folder to install (default: the repository of this script)
#   --python PY     interpreter for the venv (default: python3; needs >= 3.11)
#   -h, --help      this text
# pip options come from the environment as usual (PIP_INDEX_URL, PIP_NO_INDEX, PIP_FIND_LINKS, ...).
set -euo pipefail

HERE="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
ROOT="${DESTDIR:-}"
SOURCE="$(dirname "$HERE")"
PYTHON=python3
NAME=shsts-rt

usage() { sed -n '2,/^set -euo/p' "$0" | sed '$d; s/^# \{0,1\}//'; }
die() { echo "install.sh: $*" >&2; exit 1; }

while [ $# -gt 0 ]; do
  case "$1" in
    --root) [ $# -ge 2 ] || die "--root needs a folder"; ROOT="$2"; shift 2 ;;
    --root=*) ROOT="${1#--root=}"; shift ;;
    --source) [ $# -ge 2 ] || die "--source needs a wheel or a folder"; SOURCE="$2"; shift 2 ;;
    --source=*) SOURCE="${1#--source=}"; shift ;;
    --python) [ $# -ge 2 ] || die "--python needs an interpreter"; PYTHON="$2"; shift 2 ;;
    -h|--help) usage; exit 0 ;;
    *) die "unknown option $1 (see --help)" ;;
  esac
done

ROOT="${ROOT%/}"
[ -n "$ROOT" ] && ROOT="$(mkdir -p "$ROOT" && cd "$ROOT" && pwd)"
SYSTEM=1  # a real installation: user, ownership, systemctl
[ -n "$ROOT" ] && SYSTEM=0
if [ "$SYSTEM" = 1 ] && [ "$(id -u)" != 0 ]; then
  die "run as root (sudo $0), or give --root DIR for a test installation"
fi
[ -e "$SOURCE" ] || die "--source $SOURCE: no such file or folder"
"$PYTHON" -c 'import sys; sys.exit(sys.version_info < (3, 11))' 2>/dev/null \
  || die "$PYTHON is not Python >= 3.11 (give --python)"

OPT="$ROOT/opt/$NAME"
VENV="$OPT/.venv"
ETC="$ROOT/etc/$NAME"
UNIT_DIR="$ROOT/etc/systemd/system"
BIN_DIR="$ROOT/usr/local/bin"
step() { echo "==> $*"; }

# 1. user and group
if [ "$SYSTEM" = 1 ]; then
  if ! getent group "$NAME" >/dev/null; then
    step "group $NAME"; groupadd --system "$NAME"
  fi
  if ! id -u "$NAME" >/dev/null 2>&1; then
    step "system user $NAME"
    useradd --system --gid "$NAME" --home-dir "/var/lib/$NAME" --no-create-home \
      --shell /usr/sbin/nologin --comment "shsts-rt control daemon" "$NAME"
  fi
else
  step "--root $ROOT: no system user, no ownership changes, no systemctl"
fi

# 2. venv + package
mkdir -p "$OPT"
if [ ! -x "$VENV/bin/python" ]; then
  step "venv $VENV"
  "$PYTHON" -m venv "$VENV"
fi
step "installing $SOURCE into $VENV"
PIP=("$VENV/bin/python" -m pip install --quiet --disable-pip-version-check --no-warn-script-location)
"${PIP[@]}" --upgrade "$SOURCE"                 # the package and its dependencies
"${PIP[@]}" --no-deps --force-reinstall "$SOURCE"  # the same version again (an upgrade from a clone)
"$VENV/bin/shsts-rt" --version >/dev/null || die "the installed shsts-rt does not start"
for doc in README.md docs/daemon.md; do
  [ -f "$(dirname "$HERE")/$doc" ] && install -m 0644 "$(dirname "$HERE")/$doc" "$OPT/$(basename "$doc")"
done

# 3. configuration (kept when present)
step "configuration $ETC"
"$VENV/bin/shsts-rt" init-config "$ETC" | sed 's/^/    /'
if [ "$SYSTEM" = 1 ]; then
  chown root:"$NAME" "$ETC" "$ETC"/*.yaml
  chmod 0750 "$ETC"
  chmod 0640 "$ETC"/*.yaml
fi
"$VENV/bin/shsts-rt" check-config "$ETC/$NAME.yaml" >/dev/null \
  || die "$ETC/$NAME.yaml does not validate (see above); fix it and run install.sh again"

# 4. unit
step "unit $UNIT_DIR/$NAME.service"
mkdir -p "$UNIT_DIR"
install -m 0644 "$HERE/$NAME.service" "$UNIT_DIR/$NAME.service"
if command -v systemd-analyze >/dev/null 2>&1; then
  # the unit runs /usr/bin/env /opt/...: verify does not need /opt, so this works for --root too
  if ! out="$(systemd-analyze verify "$UNIT_DIR/$NAME.service" 2>&1)" || grep -q "$NAME.service" <<<"$out"; then
    echo "$out" >&2
    die "systemd-analyze verify found problems in $UNIT_DIR/$NAME.service"
  fi
else
  echo "    (systemd-analyze not installed: unit not verified)"
fi

# 5. link for operators
mkdir -p "$BIN_DIR"
ln -sfn "/opt/$NAME/.venv/bin/shsts-rt" "$BIN_DIR/shsts-rt"
step "link $BIN_DIR/shsts-rt -> /opt/$NAME/.venv/bin/shsts-rt"

# 6. systemd
if [ "$SYSTEM" = 1 ] && command -v systemctl >/dev/null 2>&1 && [ -d /run/systemd/system ]; then
  systemctl daemon-reload
  systemctl enable --quiet "$NAME.service"
  if systemctl is-active --quiet "$NAME.service"; then
    step "restarting the running service (upgrade)"
    systemctl restart "$NAME.service"
  fi
fi

cat <<EOF

shsts-rt $("$VENV/bin/shsts-rt" --version | cut -d' ' -f2) installed.
Next:
  1. set the PLC address (plc.host, plc.port) in /etc/$NAME/$NAME.yaml
     and check it:        shsts-rt check-config /etc/$NAME/$NAME.yaml
  2. start it:            sudo systemctl start $NAME      (enabled: starts at boot)
  3. watch it:            shsts-rt status --watch          (operators: sudo usermod -aG $NAME USER)
                          journalctl -u $NAME -f
EOF
