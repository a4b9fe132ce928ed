#!/usr/bin/env bash
# Brings the PLCs' SocketCAN interface up at the bus's 250 kbit/s (deploy/excavator.dbc)
# with automatic bus-off recovery, before `excavator serve --can can0` opens it.
#
#   can0-up.sh [--wait SECONDS] [--bitrate BPS] [--restart-ms MS] [--txqueuelen N] [IFACE]
#
# IFACE defaults to can0. Idempotent: an interface that is already up with these
# settings is left alone (taking it down would cut a running service off the bus);
# otherwise it is taken down, configured and brought up. A virtual interface (vcan, for
# bench tests) has no bitrate and is only brought up. --wait waits that many seconds for
# the interface to appear (a USB adapter that enumerates late at boot); can0.service
# passes --wait 20. Needs root (CAP_NET_ADMIN) to change anything. Exit status: 0 up
# as asked, 1 failure (the reason on stderr), 2 bad arguments.
set -euo pipefail

bitrate=250000
# Bus-off recovery after 100 ms instead of staying off the bus until someone intervenes;
# the service latches a fault meanwhile (the PLC neutralises the valves on its own).
restart_ms=100
# The kernel's default for CAN. Kept short on purpose: with 3 frames per 10 ms tick a
# longer queue would hold stale valve commands and send them late after a blocked bus;
# a full queue drops frames, which the service counts.
txqueuelen=10
wait_s=0
iface=can0

usage() {
  sed -n '2,13p' "$0" | sed 's/^# \{0,1\}//'
}
die() {
  echo "can0-up.sh: error: $*" >&2
  exit 1
}
bad_usage() {
  echo "can0-up.sh: $*" >&2
  echo "usage: can0-up.sh [--wait SECONDS] [--bitrate BPS] [--restart-ms MS] [--txqueuelen N] [IFACE]" >&2
  exit 2
}
number() { # name value
  [[ "$2" =~ ^[0-9]+$ ]] || bad_usage "$1 expects a whole number, got '$2'"
}

positional=0
while [ "$#" -gt 0 ]; do
  case "$1" in
    -h | --help)
      usage
      exit 0
      ;;
    --wait | --bitrate | --restart-ms | --txqueuelen)
      [ "$#" -ge 2 ] || bad_usage "$1 needs a value"
      number "$1" "$2"
      case "$1" in
        --wait) wait_s=$2 ;;
        --bitrate) bitrate=$2 ;;
        --restart-ms) restart_ms=$2 ;;
        --txqueuelen) txqueuelen=$2 ;;
      esac
      shift 2
      ;;
    -*) bad_usage "unknown option $1" ;;
    *)
      [ "$positional" -eq 0 ] || bad_usage "one interface only (got '$iface' and '$1')"
      iface=$1
      positional=1
      shift
      ;;
  esac
done
[[ "$iface" =~ ^[A-Za-z0-9_.-]{1,15}$ ]] || bad_usage "'$iface' is not an interface name"
[ "$bitrate" -gt 0 ] || bad_usage "--bitrate must be positive"
[ "$txqueuelen" -gt 0 ] || bad_usage "--txqueuelen must be positive"

command -v ip >/dev/null 2>&1 || die "the 'ip' command is missing (apt-get install iproute2)"

# Runs `ip link set dev IFACE ARGS...`, naming what failed and why.
set_link() {
  local out hint=""
  [ "$EUID" -eq 0 ] || hint=" (changing a link needs root: run it with sudo)"
  if ! out=$(ip link set dev "$iface" "$@" 2>&1); then
    die "'ip link set dev $iface $*' failed: ${out:-no message}$hint"
  fi
}

# The interface, waiting for it up to --wait seconds.
waited=0
until ip link show dev "$iface" >/dev/null 2>&1; do
  if [ "$waited" -ge "$wait_s" ]; then
    msg="no network interface '$iface'"
    [ "$wait_s" -gt 0 ] && msg="$msg after waiting ${wait_s} s"
    die "$msg: is the CAN adapter connected and its driver loaded? ('ip -br link' lists the interfaces, 'dmesg' shows the driver's messages)"
  fi
  sleep 1
  waited=$((waited + 1))
done

details() { ip -details link show dev "$iface"; }
info=$(details) || die "cannot read the settings of $iface"
grep -q 'link/can' <<<"$info" ||
  die "$iface is not a CAN interface (its link type is $(grep -Eo 'link/[^ ]+' <<<"$info" | head -n 1 || true); 'ip -br link' lists the interfaces)"

is_up() { head -n 1 <<<"$1" | grep -Eq '<([^>]*,)?UP(,[^>]*)?>'; }
field() { # text key: the number after "key " in the details
  grep -Eo "(^|[[:space:]])$2 [0-9]+" <<<"$1" | head -n 1 | awk '{print $2}' || true
}
summary() {
  local text state
  text=$(details)
  state=$(grep -Eo 'can state [A-Z-]+' <<<"$text" | awk '{print $3}' || true)
  echo "$iface up: bitrate $(field "$text" bitrate), restart-ms $(field "$text" restart-ms), txqueuelen $(field "$text" qlen)${state:+, CAN state $state}"
}

if grep -Eq '^[[:space:]]*vcan([[:space:]]|$)' <<<"$info"; then
  # A virtual CAN interface: no bit timing to set.
  if is_up "$info"; then
    echo "$iface (virtual CAN) is already up"
  else
    set_link up
    echo "$iface (virtual CAN) up"
  fi
  exit 0
fi

if is_up "$info" &&
  [ "$(field "$info" bitrate)" = "$bitrate" ] &&
  [ "$(field "$info" restart-ms)" = "$restart_ms" ] &&
  [ "$(field "$info" qlen)" = "$txqueuelen" ]; then
  echo "$iface is already up as asked; left alone"
  summary
  exit 0
fi

# The bit timing can only be changed while the interface is down.
if is_up "$info"; then
  set_link down
fi
set_link type can bitrate "$bitrate" restart-ms "$restart_ms"
set_link txqueuelen "$txqueuelen"
set_link up

info=$(details) || die "cannot read the settings of $iface"
is_up "$info" || die "$iface did not come up: $(head -n 1 <<<"$info")"
[ "$(field "$info" bitrate)" = "$bitrate" ] ||
  die "$iface runs at bitrate $(field "$info" bitrate), not $bitrate (does the adapter support it?)"
summary
