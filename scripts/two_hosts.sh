#!/usr/bin/env bash
# The node graph split across two "hosts": network namespaces joined by a veth pair (needs root).
#   host A (10.77.0.1, a GPU workstation): prior, mapping, backend
#   host B (10.77.0.2, the arm's computer): tracking, and the bag replay standing in for the camera
# Only the addresses inside the namespaces exist; DDS discovers across the veth with discovery range
# SUBNET and the same ROS_DOMAIN_ID on both sides.
# Usage: sudo scripts/two_hosts.sh [MAX_FRAMES] [OUT_DIR]
set -euo pipefail
cd "$(dirname "$0")/.."
MAX_FRAMES=${1:-10}
OUT=${2:-$(mktemp -d /tmp/unpose_two_hosts.XXXX)}
A=unpose_hostA_$$
B=unpose_hostB_$$
VENV=${VENV:-.venv}
export ROS_DOMAIN_ID=${ROS_DOMAIN_ID:-$((100 + $$ % 100))}
# unpose launch keeps a graph on this machine (LOCALHOST) unless told otherwise: say SUBNET.
export ROS_AUTOMATIC_DISCOVERY_RANGE=SUBNET
unset ROS_LOCALHOST_ONLY

cleanup() {
    [[ -n "${GRAPH_A:-}" ]] && kill -INT "$GRAPH_A" 2>/dev/null && wait "$GRAPH_A" 2>/dev/null || true
    [[ -n "${GRAPH_B:-}" ]] && kill -INT "$GRAPH_B" 2>/dev/null && wait "$GRAPH_B" 2>/dev/null || true
    ip netns del "$A" 2>/dev/null || true
    ip netns del "$B" 2>/dev/null || true
}
trap cleanup EXIT

ip netns add "$A"
ip netns add "$B"
ip link add "veth$$a" type veth peer name "veth$$b"
ip link set "veth$$a" netns "$A"
ip link set "veth$$b" netns "$B"
ip -n "$A" addr add 10.77.0.1/24 dev "veth$$a"
ip -n "$B" addr add 10.77.0.2/24 dev "veth$$b"
for ns in "$A" "$B"; do ip -n "$ns" link set lo up; done
ip -n "$A" link set "veth$$a" up
ip -n "$B" link set "veth$$b" up
# DDS discovery is multicast: give it a route (the only way out of each namespace is the veth).
ip -n "$A" route add default dev "veth$$a"
ip -n "$B" route add default dev "veth$$b"

mkdir -p "$OUT"
echo "[two-hosts] ROS_DOMAIN_ID=$ROS_DOMAIN_ID, host A $A (prior, mapping, backend), host B $B (tracking, replay)"
ip netns exec "$A" "$VENV/bin/unpose" launch --nodes prior mapping backend --model-dir "$OUT/models_A" \
    --log-dir "$OUT/logs_A" &
GRAPH_A=$!
ip netns exec "$B" "$VENV/bin/unpose" launch --nodes tracking --model-dir "$OUT/models_B" --log-dir "$OUT/logs_B" &
GRAPH_B=$!
sleep 5
ip netns exec "$B" "$VENV/bin/unpose" replay bags/lmo_scene2 --rate 0 --no-launch --max-frames "$MAX_FRAMES" \
    --out "$OUT/replay"
"$VENV/bin/python" - "$OUT/replay/results.json" <<'EOF'
import json, sys
r = json.load(open(sys.argv[1]))
objs = r.get("objects", {})
print(f"[two-hosts] frames with output: {r.get('frames_with_output')}; estimates per object: "
      + ", ".join(f"{k}: {v.get('estimated', 0)}" for k, v in objs.items())
      + "; topics recorded on host B: " + ", ".join(sorted(r.get("recorded", {}))))
sys.exit(0 if r.get("frames_with_output", 0) > 0 and any(v.get("estimated", 0) for v in objs.values()) else 1)
EOF
