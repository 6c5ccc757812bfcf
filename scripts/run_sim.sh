#!/usr/bin/env bash
# The simulated tethered flight, the project's main job.
#
# usage: scripts/run_sim.sh [CONFIG] [--duration S] [--run-dir DIR] [--ports free]
#                           [--replay-fps F] [--compose "a b c" | separate] [--params FILE]
#                           [--handoff "TOPIC TOPIC" | none]
#                           [--mavlink-proxy AUTOPILOT_PORT:BRIDGE_PORT]
#        scripts/run_sim.sh [CONFIG] --in-process [SCENARIO ARGS...]
#
#   CONFIG         config/<CONFIG>.yaml (default: cable).
#   --duration S   seconds of flight after arming (default: 30).
#   --run-dir DIR  logs, bag and report go here (default: runs/<date>-<time>-<CONFIG>).
#   --ports free   the simulator and the drivers use free ports picked for this run (written
#                  to DIR/ports.yaml) instead of the config's fixed SITL ports, so several
#                  flights can run side by side on one machine (each in its own ROS_DOMAIN_ID).
#   --mavlink-proxy A:B
#                  with --ports free: the autopilot's MAVLink goes through a UDP proxy that the
#                  caller runs (tools/fault_injection.py, to cut the link): the emulator sends
#                  to 127.0.0.1:A, the bridge listens on 127.0.0.1:B.
#   --compose "a b" | separate
#                  run these nodes in one process (scripts/launch_stack.sh --compose), or
#                  every node in its own process; default: the `/**/launch` block of the
#                  params files (config/base.yaml: imu_ingest, estimator and controller in
#                  one process, `composed`).
#   --handoff "T T" | none
#                  topics the composed process hands from node to node directly
#                  (scripts/launch_stack.sh --handoff); default: the `/**/launch` block.
#   --params FILE  an extra params file for every node, after CONFIG (its values win;
#                  repeatable), e.g. other rates; the mission reads CONFIG alone.
#   --sitl         accepted for compatibility: the software-in-the-loop flight is the default.
#   --replay-fps F frames per second of bag time of the report's 3D replay (default: that of
#                  tools/analyze_bag.py, 10); the CI flights use fewer to save rendering time.
#
# The software-in-the-loop flight (the main job): the simulator node emulates the PX4
# autopilot (MAVLink over UDP), the winch motor controller (ODrive ASCII over TCP) and the
# gimbal encoder board (line protocol over TCP), all on 127.0.0.1; the whole node set runs
# against it exactly as on the vehicle (scripts/launch_stack.sh), the mission client engages
# the controller, enters OFFBOARD, arms, reaches the tether setpoint and flies a tension
# profile and a figure-eight relative to the moving platform (tools/mission.py), then ends
# safely (it disarms only a landed vehicle; in the air it leaves the controller holding).
# The flight is judged from live evidence: the mission watches every node's PID and the
# nodes' /diagnostics counters, and this script watches the launcher (a node that dies ends
# the flight, named). Everything is recorded; the bag is analysed at the end (tools/analyze_bag.py:
# tracking and link-force RMS against ground truth, estimator errors, command latency,
# message rates, PNG plots, the 3D replay with its key frames and summary.md in DIR/report/).
#
#   --in-process   the same mission planned and flown in one process without ROS
#                  (tools/scenario.py): flatness feasibility, the feed-forward open loop and
#                  the configuration's controller closed loop on the reference plant,
#                  optionally on the observers (--estimator observer); see
#                  `python -m tethered_uav_ros.tools.scenario --help`. Report:
#                  results/scenario/<CONFIG>/summary.md and closed_loop.png.
#
# SIGINT / SIGTERM (to the script's PID or its process group, whatever the parent's signal
# dispositions) are forwarded once to the mission as SIGINT, so its stop sequence runs; then
# the stack is stopped (the bag is finalised) and the bag is analysed as after a flight.
#
# A failed flight (a node died, the mission failed or stalled, a node did not stop cleanly)
# is still analysed on its partial bag; the report says FLIGHT FAILED and why, first
# (DIR/report/summary.md), and so does the last line of this script.
#
# Exit status: 130 (SIGINT) or 143 (SIGTERM) when interrupted; else that of the mission if
# it failed (see tools/mission.py: 6 a node died, 7 stalled, ...); else 6 when the launcher
# reported a node that died, 1 when a node did not stop cleanly; else that of the analysis.
set -euo pipefail

ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
# shellcheck source=scripts/lib_launch.sh
source "$ROOT/scripts/lib_launch.sh"
tl_restore_signals "${BASH_SOURCE[0]}" "$@"
cd "$ROOT"
"$ROOT/scripts/setup_venv.sh"
PYTHON="$ROOT/.venv/bin/python"

CONFIG=cable
if [[ $# -gt 0 && "$1" != -* ]]; then
    CONFIG=$1
    shift
fi
if [[ "${1:-}" == -h || "${1:-}" == --help ]]; then
    sed -n '2,/^set -euo/p' "${BASH_SOURCE[0]}" | sed '$d' | sed 's/^# \{0,1\}//'
    exit 0
fi
if [[ "${1:-}" == --in-process ]]; then
    shift
    export MPLBACKEND="${MPLBACKEND:-Agg}"
    exec "$PYTHON" -m tethered_uav_ros.tools.scenario --config "$CONFIG" "$@"
fi
DURATION_S=30
RUN_DIR=""
PORTS=config
MAVLINK_PROXY=""
ANALYSIS_ARGS=()
COMPOSE_ARGS=()
EXTRA_ARGS=()
while [[ $# -gt 0 ]]; do
    case "$1" in
        --duration) DURATION_S=$2; shift 2 ;;
        --run-dir) RUN_DIR=$2; shift 2 ;;
        --ports)
            [[ "${2:-}" == free || "${2:-}" == config ]] \
                || { echo "run_sim.sh: --ports takes 'free' or 'config'" >&2; exit 2; }
            PORTS=$2; shift 2 ;;
        --compose)
            [[ -n "${2:-}" ]] || { echo "run_sim.sh: --compose takes node names or 'separate'" >&2; exit 2; }
            COMPOSE_ARGS+=(--compose "$2"); shift 2 ;;
        --handoff)
            [[ -n "${2:-}" ]] || { echo "run_sim.sh: --handoff takes topic names or 'none'" >&2; exit 2; }
            COMPOSE_ARGS+=(--handoff "$2"); shift 2 ;;
        --params)
            [[ -f "${2:-}" ]] || { echo "run_sim.sh: --params takes an existing params file" >&2; exit 2; }
            EXTRA_ARGS+=(--params "$(realpath "$2")"); shift 2 ;;
        --sitl) shift ;;
        --mavlink-proxy)
            [[ "${2:-}" =~ ^[0-9]+:[0-9]+$ ]] \
                || { echo "run_sim.sh: --mavlink-proxy takes AUTOPILOT_PORT:BRIDGE_PORT" >&2; exit 2; }
            MAVLINK_PROXY=$2; shift 2 ;;
        --replay-fps)
            # Checked now, not after the flight: analyze_bag.py takes (0, 60].
            [[ "${2:-}" =~ ^[0-9]+([.][0-9]+)?$ ]] \
                && awk -v f="$2" 'BEGIN { exit !(f > 0 && f <= 60) }' \
                || { echo "run_sim.sh: --replay-fps takes a number in (0, 60]" >&2; exit 2; }
            ANALYSIS_ARGS+=(--replay-fps "$2"); shift 2 ;;
        *) echo "run_sim.sh: unknown argument '$1' (see --help)" >&2; exit 2 ;;
    esac
done

# DDS stays on the loopback interface in a documented default domain; set ROS_DOMAIN_ID (and
# ROS_AUTOMATIC_DISCOVERY_RANGE=SUBNET) yourself to share the run with other machines.
export ROS_AUTOMATIC_DISCOVERY_RANGE="${ROS_AUTOMATIC_DISCOVERY_RANGE:-LOCALHOST}"
export ROS_DOMAIN_ID="${ROS_DOMAIN_ID:-42}"
export MPLBACKEND="${MPLBACKEND:-Agg}"
[[ -n "$RUN_DIR" ]] || RUN_DIR="$ROOT/runs/$(date +%Y%m%d-%H%M%S)-$CONFIG"
mkdir -p "$RUN_DIR"

# What the analysis needs (ground truth, estimates, references, commands) and what a user
# looks at first (the 3D markers of the truth and the estimate, for rviz or Foxglove on the
# bag); the raw MAVLink IMU duplicates imu/data and is left out to save CPU.
TOPICS=(tether/state vehicle/odom sim/truth/tether_state sim/truth/vehicle_odom
        sim/truth/wrench controller/reference controller/error controller/compensator
        cmd/body_rate_thrust cmd/wrench winch/command winch/joint_state gimbal/joint_state
        imu/data platform/odom mavlink/armed mavlink/mode mavlink/latency /diagnostics
        sim/truth/markers tether/markers mission/phase estimator/health sim/truth/contact
        operation/phase operation/landed)

PORT_PARAMS=()
if [[ -n $MAVLINK_PROXY && $PORTS != free ]]; then
    echo "run_sim.sh: --mavlink-proxy needs --ports free" >&2
    exit 2
fi
if [[ $PORTS == free ]]; then
    # Ports the kernel hands out now (bound to 127.0.0.1, then released): a later bind can in
    # principle lose the race to another program, which the simulator then reports at start.
    "$PYTHON" - "$RUN_DIR/ports.yaml" "$MAVLINK_PROXY" <<'PORTS_PY'
import socket
import sys


def free(kind):
    with socket.socket(socket.AF_INET, kind) as sock:
        sock.bind(('127.0.0.1', 0))
        return sock.getsockname()[1]


winch, gimbal = free(socket.SOCK_STREAM), free(socket.SOCK_STREAM)
listen, remote = free(socket.SOCK_DGRAM), free(socket.SOCK_DGRAM)
# Through a proxy: the emulator sends to its autopilot-side port, the bridge listens on its own.
bridge = remote
if sys.argv[2]:
    remote, bridge = (int(port) for port in sys.argv[2].split(':'))
with open(sys.argv[1], 'w') as out:
    out.write(f'''# Free ports picked by run_sim.sh --ports free for this run.
/**/sim:
  ros__parameters:
    winch: {{port: {winch}}}
    gimbal: {{port: {gimbal}}}
    px4: {{listen_port: {listen}, remote_port: {remote}}}
/**/mavlink_bridge:
  ros__parameters:
    connection_url: udpin:127.0.0.1:{bridge}
/**/winch_driver:
  ros__parameters:
    port_url: socket://127.0.0.1:{winch}
/**/gimbal_driver:
  ros__parameters:
    port_url: socket://127.0.0.1:{gimbal}
''')
PORTS_PY
    PORT_PARAMS=(--params "$RUN_DIR/ports.yaml")
fi

echo "run_sim.sh: $CONFIG, ${DURATION_S} s of flight, ROS_DOMAIN_ID=$ROS_DOMAIN_ID, run in $RUN_DIR"
# Job control: the launcher and the mission get process groups of their own, so a terminal's
# Ctrl-C reaches only this script, which forwards exactly one signal to each (a second SIGINT
# would interrupt the mission's stop sequence); and their SIGINT is not ignored as that of a
# plain background job of a script is.
set -m
INTERRUPTED=""
trap 'INTERRUPTED=INT' INT
trap 'INTERRUPTED=TERM' TERM
"$ROOT/scripts/launch_stack.sh" "$CONFIG" --run-dir "$RUN_DIR" --no-setup "${PORT_PARAMS[@]}" \
    "${COMPOSE_ARGS[@]}" "${EXTRA_ARGS[@]}" --record "${TOPICS[@]}" > "$RUN_DIR/launch.log" 2>&1 < /dev/null &
LAUNCHER=$!
rm -f "$RUN_DIR/mission.json"
"$PYTHON" -m tethered_uav_ros.tools.mission --config "$CONFIG" --duration "$DURATION_S" \
    --pids "$RUN_DIR/pids" --result "$RUN_DIR/mission.json" < /dev/null &
MISSION=$!

# wait_for PID TIMEOUT_S: wait until PID ends or TIMEOUT_S passed (a signal does not end it).
wait_for() {
    local deadline=$((SECONDS + $2))
    while kill -0 "$1" 2> /dev/null && ((SECONDS < deadline)); do
        sleep 0.1
    done
    ! kill -0 "$1" 2> /dev/null
}

# stop_mission WHY: SIGINT to the mission once (its safe ending runs), escalated after
# MISSION_STOP_TIMEOUT_S.
MISSION_STOP_TIMEOUT_S=30
forwarded=""
stop_mission() {
    forwarded=1
    echo "run_sim.sh: $1: stopping the mission (pid $MISSION) and the stack" >&2
    kill -INT "$MISSION" 2> /dev/null || true
    if ! wait_for "$MISSION" "$MISSION_STOP_TIMEOUT_S"; then
        echo "run_sim.sh: the mission did not end ${MISSION_STOP_TIMEOUT_S} s after" \
            "SIGINT: SIGTERM, then SIGKILL" >&2
        kill -TERM "$MISSION" 2> /dev/null || true
        wait_for "$MISSION" 5 || kill -KILL "$MISSION" 2> /dev/null || true
    fi
}

# Until the mission ends: SIGINT / SIGTERM to this script are forwarded to it once (as
# SIGINT); a launcher that ends first (a node died: it stopped the others) stops it too.
launcher_rc=""
while kill -0 "$MISSION" 2> /dev/null; do
    who=""
    status=0
    if [[ -z "$launcher_rc" ]]; then
        wait -n -p who "$MISSION" "$LAUNCHER" 2> /dev/null || status=$?
    else
        wait "$MISSION" 2> /dev/null || true
    fi
    if [[ "${who:-}" == "$LAUNCHER" ]]; then
        launcher_rc=$status
    fi
    if [[ -n "$INTERRUPTED" && -z "$forwarded" ]]; then
        stop_mission "SIG$INTERRUPTED"
    elif [[ -n "$launcher_rc" && -z "$forwarded" ]] && kill -0 "$MISSION" 2> /dev/null; then
        stop_mission "the stack ended during the flight ($(tail -n 1 "$RUN_DIR/launch.log"))"
    fi
done
mission_rc=0
if [[ "${who:-}" == "$MISSION" ]]; then
    mission_rc=$status
else
    wait "$MISSION" 2> /dev/null || mission_rc=$?
fi

if kill -0 "$LAUNCHER" 2> /dev/null; then
    kill -TERM "$LAUNCHER" 2> /dev/null || true
fi
# The launcher stops every node (SIGINT, escalating) and so finalises the bag.
while kill -0 "$LAUNCHER" 2> /dev/null; do
    wait "$LAUNCHER" 2> /dev/null || true
done
if [[ -z "$launcher_rc" ]]; then
    launcher_rc=0
    wait "$LAUNCHER" 2> /dev/null || launcher_rc=$?
fi
trap - INT TERM
set +m
echo "run_sim.sh: stack stopped; $(tail -n 1 "$RUN_DIR/launch.log")"

# Why the flight failed, if it did: the node that died first (the launcher names it), else
# the mission's reason, else the nodes that did not stop cleanly.
failure=""
status_rc=0
died="$(grep -o 'FAILED: node .* died first .*' "$RUN_DIR/launch.log" | head -n 1 || true)"
mission_reason="$("$PYTHON" -c 'import json, sys; print(json.load(open(sys.argv[1]))["reason"])' \
    "$RUN_DIR/mission.json" 2> /dev/null || true)"
if [[ -n "$died" ]]; then
    failure="${died#FAILED: }"
    status_rc=6
fi
if [[ $mission_rc -ne 0 && -z "$INTERRUPTED" ]]; then
    failure="${failure:+$failure; }mission exit $mission_rc: ${mission_reason:-no result}"
    # A mission this script stopped because a node died exits 130 (its interrupted code)
    # unless it saw the death itself first: the flight failed because of the node (6), nobody
    # interrupted it (kill9_imu_ingest ended "FLIGHT FAILED (exit 130)" in the fault table).
    if [[ -z "$died" || -z "$forwarded" || $mission_rc -ne 130 ]]; then
        status_rc=$mission_rc
    fi
elif [[ -n "$INTERRUPTED" ]]; then
    failure="${failure:+$failure; }interrupted by SIG$INTERRUPTED"
fi
if [[ -z "$failure" && $launcher_rc -ne 0 ]]; then
    failure="$(grep -o 'FAILED: .*' "$RUN_DIR/launch.log" | tail -n 1 || true)"
    failure="${failure#FAILED: }"
    failure="${failure:-launcher exit $launcher_rc}"
    status_rc=1
fi

analysis_rc=0
"$PYTHON" -m tethered_uav_ros.tools.analyze_bag "$RUN_DIR/bag" --out "$RUN_DIR/report" \
    --config "$(ls "$ROOT/config/$CONFIG.yaml" 2> /dev/null || echo "$CONFIG")" \
    --failure "$failure" "${ANALYSIS_ARGS[@]}" || analysis_rc=$?
echo "run_sim.sh: report in $RUN_DIR/report/summary.md (logs in $RUN_DIR/logs)"
if [[ -n "$INTERRUPTED" ]]; then
    echo "run_sim.sh: interrupted by SIG$INTERRUPTED (mission exit $mission_rc; $failure)" >&2
    [[ $INTERRUPTED == INT ]] && exit 130
    exit 143
fi
if [[ $status_rc -ne 0 ]]; then
    echo "run_sim.sh: FLIGHT FAILED (exit $status_rc): $failure" >&2
    exit "$status_rc"
fi
exit "$analysis_rc"
