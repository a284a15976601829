#!/bin/sh
# Run a command inside a fresh, private network namespace set up for the udp_multicast bench:
# lo up with multicast on and a route for 224.0.0.0/4 on lo, nothing else. No bench traffic
# can leave the machine: the namespace has no other interface. The namespace dies with the
# command.
#
#   hal/bench/netns.sh pneuservo sim-plant --config configs/default.yaml -i udp_multicast -c 239.74.163.2
#
# Needs CAP_SYS_ADMIN (root); as a normal user it falls back to a user namespace.
set -eu
[ $# -gt 0 ] || { echo "usage: $0 COMMAND [ARG...]" >&2; exit 2; }
SETUP='ip link set lo up && ip link set lo multicast on && ip route add 224.0.0.0/4 dev lo'
if [ "$(id -u)" -eq 0 ]; then
    exec unshare --net -- sh -c "$SETUP && exec \"\$@\"" netns "$@"
fi
exec unshare --user --map-root-user --net -- sh -c "$SETUP && exec \"\$@\"" netns "$@"
