#!/usr/bin/env bash
# Install, update or roll back oetdm on a microscope PC (Debian/Ubuntu, systemd). Run as root.
#
#   deploy/install.sh [--source DIR|WHEEL] [--python PYTHON] [--no-start] [--force]
#       a new release: /opt/oetdm/releases/<version> (its own virtual environment), the user
#       oetdm, /etc/oetdm (kept if present), the udev rule, the unit; then `current` -> it.
#   deploy/install.sh --rollback [RELEASE]     current -> RELEASE (default: the previous one)
#   deploy/install.sh --list                   releases, newest last, current marked
#
# Layout: /opt/oetdm/releases/<version>/ (a venv + deploy/), /opt/oetdm/current -> one of them,
# /opt/oetdm/.venv -> current (what the unit's ExecStart names). See deploy/README.md.
set -euo pipefail

PREFIX=/opt/oetdm
ETC=/etc/oetdm
USER_NAME=oetdm
KEEP=4
here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
source_path="$(dirname "$here")"
python=python3
action=install
start=1
force=0
rollback_to=""

die() { echo "install.sh: error: $*" >&2; exit 1; }
say() { echo "==> $*" >&2; }

while [ $# -gt 0 ]; do
  case "$1" in
    --source) source_path="${2:?--source needs a path}"; shift 2 ;;
    --python) python="${2:?--python needs a command}"; shift 2 ;;
    --no-start) start=0; shift ;;
    --force) force=1; shift ;;
    --rollback) action=rollback; if [ $# -gt 1 ] && [ "${2#-}" = "$2" ]; then rollback_to="$2"; shift; fi; shift ;;
    --list) action=list; shift ;;
    -h|--help) sed -n '2,12p' "$0"; exit 0 ;;
    *) die "unknown argument $1 (see --help)" ;;
  esac
done

releases() { ls -1tr "$PREFIX/releases" 2>/dev/null || true; }
current_release() { basename "$(readlink -f "$PREFIX/current" 2>/dev/null || echo none)"; }

# Point a symlink at a target atomically (rename over the old link).
swap_link() {
  local target="$1" link="$2"
  ln -sfn "$target" "$link.new"
  mv -Tf "$link.new" "$link"
}

restart_service() {
  [ "$start" = 1 ] || { say "not starting (--no-start)"; return; }
  if command -v systemctl >/dev/null && [ -d /run/systemd/system ]; then
    systemctl enable oetdm.service >/dev/null
    systemctl restart oetdm.service
    systemctl --no-pager --lines=5 status oetdm.service || true
  else
    say "systemd is not running here: start it later with 'systemctl enable --now oetdm'"
  fi
}

ensure_user() {
  for g in dialout video render; do
    getent group "$g" >/dev/null || groupadd --system "$g"
  done
  if ! id "$USER_NAME" >/dev/null 2>&1; then
    say "creating system user $USER_NAME"
    useradd --system --user-group --home-dir /var/lib/oetdm --no-create-home \
      --shell /usr/sbin/nologin --comment "oetdm daemon" "$USER_NAME"
  fi
  usermod -a -G dialout,video,render "$USER_NAME"
}

release_name() {
  # <version>[+g<commit>] from the source tree; a wheel's version from its file name.
  local version commit=""
  if [ -f "$source_path" ]; then
    version="$(basename "$source_path" | cut -d- -f2)"
  else
    version="$("$python" -c 'import sys, tomllib; print(tomllib.load(open(sys.argv[1], "rb"))["project"]["version"])' "$source_path/pyproject.toml")"
    commit="$(git -C "$source_path" rev-parse --short HEAD 2>/dev/null || true)"
  fi
  echo "${version}${commit:++g$commit}"
}

install_release() {
  local name dir
  name="$(release_name)"
  dir="$PREFIX/releases/$name"
  if [ -e "$dir" ]; then
    [ "$force" = 1 ] || die "$dir exists (use --force to rebuild it, or --rollback $name)"
    [ "$(current_release)" != "$name" ] || die "$name is the current release; install another first"
    rm -rf "$dir"
  fi
  say "building release $name in $dir"
  mkdir -p "$PREFIX/releases"
  # Built in place: a venv's scripts name their interpreter by absolute path.
  "$python" -m venv "$dir"
  if ! { "$dir/bin/pip" install --quiet --upgrade pip >&2 \
         && "$dir/bin/pip" install --quiet "$source_path[field]" >&2 \
         && "$dir/bin/oetdm" --help >/dev/null; }; then
    rm -rf "$dir"
    die "building release $name failed (nothing changed)"
  fi
  cp -r "$here"/. "$dir/deploy/"
  echo "$name"
}

install_config() {
  install -d -m 0750 -o root -g "$USER_NAME" "$ETC" "$ETC/zenoh"
  [ -e "$ETC/rig.toml" ] || { install -m 0640 -o root -g "$USER_NAME" "$here/rig.example.toml" "$ETC/rig.toml"; say "edit $ETC/rig.toml for this rig"; }
  [ -e "$ETC/oetdm.env" ] || printf '%s\n' \
    '# Extra arguments of `oetdm run`, e.g. the networked Zenoh session:' \
    '# OETDM_ARGS=--zenoh-config /etc/oetdm/zenoh/rig.json5' \
    'OETDM_ARGS=' > "$ETC/oetdm.env"
  for t in rig-auth rig-mtls; do
    [ -e "$ETC/zenoh/$t.json5" ] || install -m 0640 -o root -g "$USER_NAME" "$here/zenoh/$t.json5" "$ETC/zenoh/$t.json5"
  done
  install -d -m 0750 -o "$USER_NAME" -g "$USER_NAME" /var/lib/oetdm
}

install_system_files() {
  local dir="$1"
  install -m 0644 "$dir/deploy/99-oetdm-stage.rules" /etc/udev/rules.d/99-oetdm-stage.rules
  if command -v udevadm >/dev/null; then
    udevadm control --reload || true
    udevadm trigger --subsystem-match=tty --subsystem-match=usb || true
  fi
  install -m 0644 "$dir/deploy/oetdm.service" /etc/systemd/system/oetdm.service
  # the real-time drop-in (a release from before it had none: rolled back to, none is left)
  if [ -f "$dir/deploy/oetdm.service.d/10-realtime.conf" ]; then
    install -d -m 0755 /etc/systemd/system/oetdm.service.d
    install -m 0644 "$dir/deploy/oetdm.service.d/10-realtime.conf" \
      /etc/systemd/system/oetdm.service.d/10-realtime.conf
  else
    rm -f /etc/systemd/system/oetdm.service.d/10-realtime.conf
  fi
  if command -v systemd-analyze >/dev/null; then
    systemd-analyze verify /etc/systemd/system/oetdm.service || return 1
  fi
  if [ -d /run/systemd/system ]; then systemctl daemon-reload; fi
}

activate() {
  local name="$1"
  [ -d "$PREFIX/releases/$name" ] || die "no release $name (have: $(releases | tr '\n' ' '))"
  swap_link "releases/$name" "$PREFIX/current"
  [ -L "$PREFIX/.venv" ] || swap_link current "$PREFIX/.venv"
  say "current -> releases/$name"
}

prune() {
  local keep_current keep_n
  keep_current="$(current_release)"
  keep_n=$(releases | wc -l)
  releases | head -n "$(( keep_n > KEEP ? keep_n - KEEP : 0 ))" | while read -r old; do
    [ "$old" = "$keep_current" ] || { say "removing old release $old"; rm -rf "${PREFIX:?}/releases/$old"; }
  done
}

case "$action" in
  list)
    cur="$(current_release)"
    releases | while read -r r; do echo "$r$([ "$r" = "$cur" ] && echo '   <- current')"; done
    ;;
  rollback)
    [ "$(id -u)" = 0 ] || die "run as root"
    cur="$(current_release)"
    if [ -z "$rollback_to" ]; then
      rollback_to="$(releases | grep -vxF "$cur" | tail -n 1)"
      [ -n "$rollback_to" ] || die "no other release to roll back to"
    fi
    activate "$rollback_to"
    install_system_files "$PREFIX/releases/$rollback_to"
    restart_service
    ;;
  install)
    [ "$(id -u)" = 0 ] || die "run as root"
    command -v "$python" >/dev/null || die "$python not found (apt install python3 python3-venv)"
    ensure_user
    name="$(install_release)"
    install_config
    previous="$(current_release)"
    # The unit names /opt/oetdm/.venv, so it is checked once that points at the new release.
    activate "$name"
    if ! install_system_files "$PREFIX/releases/$name"; then
      [ "$previous" = none ] || activate "$previous"
      die "the unit or udev rule of $name did not check out; current stays $previous"
    fi
    prune
    restart_service
    say "installed $name; roll back with: $0 --rollback"
    ;;
esac
