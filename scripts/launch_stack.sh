#!/usr/bin/env bash
# Start the tethered_uav_ros node stack, one background process per node, and supervise it.
#
# usage: scripts/launch_stack.sh CONFIG [--ns NAME] [--nodes "a b c"] [--run-dir DIR]
#            [--params FILE] [--timeout S] [--no-setup] [--module-prefix PREFIX]
#            [--restart N] [--restart-delay S] [--compose "a b c" | --compose separate]
#            [--handoff "TOPIC TOPIC" | --handoff none]
#            [--record [TOPIC...]]
#
#   CONFIG           config/<CONFIG>.yaml or a path to a params file (every node gets it).
#   --ns NAME        namespace of every node (default: tether).
#   --nodes "a b"    the nodes to start, in order (default: the configuration's node set, see
#                    tl_default_nodes in scripts/lib_launch.sh).
#   --run-dir DIR    logs/<node>.log, pids, status, the recorder's params and bag/ go here
#                    (default: runs/<date>-<time>-<config> in the repository). pids has a
#                    line `NAME PID` per process, and the composed process's nodes after
#                    its PID: `composed PID imu_ingest estimator controller`.
#   --params FILE    an extra params file given to every node after CONFIG (its values win);
#                    repeatable (a later file wins).
#   --timeout S      seconds (integer) of each stop stage: SIGINT, then SIGTERM, then SIGKILL
#                    (default: 10).
#   --no-setup       do not run scripts/setup_venv.sh (the venv must exist).
#   --module-prefix  node N runs as `python -m PREFIX.N` (default: tethered_uav_ros.nodes).
#   --restart N      restart a node that exits on its own up to N times (default 0: fail-stop,
#                    as in SITL; on a vehicle e.g. 3); exit 2 (invalid parameters) is final.
#   --restart-delay S  seconds (integer) before a restart (default 1).
#   --compose "a b"  run these nodes of the set in one process named `composed`
#                    (tethered_uav_ros.ros.composition: EventsExecutor, nodes with guard
#                    conditions or coroutines on a thread of their own); `separate` (or
#                    `none`) = every node in its own process. Default: `compose` of the
#                    `/**/launch` block of the params files (config/base.yaml composes
#                    imu_ingest estimator controller; CONFIG or --params may override it),
#                    else separate.
#   --handoff "T T"  topics the composed process hands from node to node directly, in the
#                    publishing call (tethered_uav_ros/ros/handoff.py; they are still
#                    published); `none`: over DDS only. Default: `handoff` of the
#                    `/**/launch` block, else none.
#   --record [T...]  record topics T (default: every project topic) to RUN_DIR/bag; adds the
#                    recorder node if the node set lacks it. Must be the last option.
#
# Every node runs as
#   python -m PREFIX.<node> --ros-args --params-file CONFIG [--params-file FILE] -r __ns:=/NS
# and the composed ones as
#   python -m tethered_uav_ros.ros.composition a b c --handoff T,T --ros-args (the same
#   arguments)
# Environment: ROS_DOMAIN_ID (default 42) and ROS_AUTOMATIC_DISCOVERY_RANGE (default LOCALHOST;
# SUBNET to split the stack over machines, see docs/launching.md) are passed on unchanged.
#
# Ctrl-C / SIGTERM stops the stack (SIGINT to each node, escalating after --timeout). Exit
# status: 0 every node exited 0 after the stop; 1 some node did not (named); 2 usage error;
# 3 a node exited on its own first (named, with its log tail; the others are stopped), or
# after its N restarts.
set -euo pipefail

ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
TL_PROG=launch_stack
# shellcheck source=scripts/lib_launch.sh
source "$ROOT/scripts/lib_launch.sh"
tl_restore_signals "${BASH_SOURCE[0]}" "$@"

usage() {
    sed -n '2,/^set -euo/p' "${BASH_SOURCE[0]}" | sed '$d' | sed 's/^# \{0,1\}//'
}

if [[ $# -eq 0 || "$1" == -h || "$1" == --help ]]; then
    usage
    [[ $# -eq 0 ]] && exit "$TL_EXIT_USAGE"
    exit 0
fi

CONFIG_ARG=$1
shift
NAMESPACE=$TL_DEFAULT_NAMESPACE
NODES=""
RUN_DIR=""
EXTRA_PARAMS=()
STOP_TIMEOUT_S=$TL_DEFAULT_STOP_TIMEOUT_S
SKIP_SETUP=0
MODULE_PREFIX=tethered_uav_ros.nodes
RECORD=0
RECORD_TOPICS=()
COMPOSE=""
HANDOFF=""

need_value() {
    [[ $# -ge 2 && -n "$2" ]] || tl_die "$TL_EXIT_USAGE" "$1 needs a value (see --help)"
}

while [[ $# -gt 0 ]]; do
    case "$1" in
        --ns) need_value "$@"; NAMESPACE="${2#/}"; shift 2 ;;
        --nodes) need_value "$@"; NODES=$2; shift 2 ;;
        --run-dir) need_value "$@"; RUN_DIR=$2; shift 2 ;;
        --params) need_value "$@"; EXTRA_PARAMS+=("$2"); shift 2 ;;
        --timeout) need_value "$@"; STOP_TIMEOUT_S=$2; shift 2 ;;
        --no-setup) SKIP_SETUP=1; shift ;;
        --module-prefix) need_value "$@"; MODULE_PREFIX=$2; shift 2 ;;
        --restart) need_value "$@"; TL_MAX_RESTARTS=$2; shift 2 ;;
        --restart-delay) need_value "$@"; TL_RESTART_DELAY_S=$2; shift 2 ;;
        --compose) need_value "$@"; COMPOSE=$2; shift 2 ;;
        --handoff) need_value "$@"; HANDOFF=$2; shift 2 ;;
        --record) RECORD=1; shift; RECORD_TOPICS=("$@"); break ;;
        -h | --help) usage; exit 0 ;;
        *) tl_die "$TL_EXIT_USAGE" "unknown argument '$1' (see --help)" ;;
    esac
done

[[ "$STOP_TIMEOUT_S" =~ ^[1-9][0-9]*$ ]] \
    || tl_die "$TL_EXIT_USAGE" "--timeout $STOP_TIMEOUT_S: must be a whole number of seconds >= 1"
[[ "$TL_MAX_RESTARTS" =~ ^[0-9]+$ ]] && ((TL_MAX_RESTARTS <= 100)) \
    || tl_die "$TL_EXIT_USAGE" "--restart $TL_MAX_RESTARTS: must be a whole number in 0..100"
[[ "$TL_RESTART_DELAY_S" =~ ^[0-9]+$ ]] \
    || tl_die "$TL_EXIT_USAGE" "--restart-delay $TL_RESTART_DELAY_S: must be a whole number of seconds"
[[ "$NAMESPACE" =~ ^[A-Za-z][A-Za-z0-9_/]*$ ]] \
    || tl_die "$TL_EXIT_USAGE" "--ns $NAMESPACE: must be a ROS namespace (letters, digits, _, /)"
for extra in "${EXTRA_PARAMS[@]}"; do
    [[ -f "$extra" ]] || tl_die "$TL_EXIT_USAGE" "--params $extra: no such file"
done

CONFIG_FILE="$(tl_resolve_config "$ROOT" "$CONFIG_ARG")"
# Every params file is stacked on the shared values (docs/interfaces.md, "Parameter files").
BASE_CONFIG_FILE="$ROOT/config/base.yaml"
[[ -n "$NODES" ]] || NODES="$(tl_default_nodes "$CONFIG_FILE")"
read -r -a NODE_LIST <<<"$NODES"
((${#NODE_LIST[@]} > 0)) || tl_die "$TL_EXIT_USAGE" "--nodes '$NODES': no node to start"
if [[ $RECORD == 1 && " ${NODE_LIST[*]} " != *" recorder "* ]]; then
    NODE_LIST+=(recorder)
fi
if [[ $RECORD == 1 && ${#RECORD_TOPICS[@]} -eq 0 ]]; then
    read -r -a RECORD_TOPICS <<<"$TL_DEFAULT_RECORD_TOPICS"
fi

if [[ -z "$RUN_DIR" ]]; then
    RUN_DIR="$ROOT/runs/$(date +%Y%m%d-%H%M%S)-$(basename "$CONFIG_FILE" .yaml)"
fi
mkdir -p "$RUN_DIR/logs"
RUN_DIR="$(realpath "$RUN_DIR")"
for i in "${!EXTRA_PARAMS[@]}"; do
    EXTRA_PARAMS[i]="$(realpath "${EXTRA_PARAMS[i]}")"
done

tl_setup_venv "$ROOT" "$SKIP_SETUP"
tl_ros_env
[[ -n "$COMPOSE" ]] \
    || COMPOSE="$(tl_config_launch compose "$BASE_CONFIG_FILE" "$CONFIG_FILE" "${EXTRA_PARAMS[@]}")"
[[ -n "$HANDOFF" ]] \
    || HANDOFF="$(tl_config_launch handoff "$BASE_CONFIG_FILE" "$CONFIG_FILE" "${EXTRA_PARAMS[@]}")"
HANDOFF="${HANDOFF:-none}"
[[ "$HANDOFF" =~ ^[A-Za-z0-9_/\ ]+$ ]] \
    || tl_die "$TL_EXIT_USAGE" "handoff '$HANDOFF': topic names separated by spaces, or none"
[[ "$COMPOSE" != none && "$COMPOSE" != separate ]] || COMPOSE=""
# The composed nodes of this node set (in the set's order); fewer than two: none.
COMPOSED=()
for node in "${NODE_LIST[@]}"; do
    [[ " $COMPOSE " != *" $node "* || "$node" == recorder ]] || COMPOSED+=("$node")
done
((${#COMPOSED[@]} >= 2)) || COMPOSED=()
tl_log "config=$CONFIG_FILE ns=/$NAMESPACE nodes='${NODE_LIST[*]}' run_dir=$RUN_DIR" \
    "restarts=$TL_MAX_RESTARTS" \
    "composed='${COMPOSED[*]:-none}' handoff='$HANDOFF'" \
    "ROS_DOMAIN_ID=$ROS_DOMAIN_ID ROS_AUTOMATIC_DISCOVERY_RANGE=$ROS_AUTOMATIC_DISCOVERY_RANGE"

if [[ " ${NODE_LIST[*]} " == *" recorder "* ]]; then
    # Written before any node starts: a topic it refuses must not leave nodes running.
    # Without --record the recorder still needs a bag path and topics: record everything.
    ((${#RECORD_TOPICS[@]} > 0)) || read -r -a RECORD_TOPICS <<<"$TL_DEFAULT_RECORD_TOPICS"
    tl_write_recorder_params "$RUN_DIR/recorder.yaml" "/$NAMESPACE/recorder" \
        "$RUN_DIR/bag" "${RECORD_TOPICS[@]}"
fi
tl_supervisor_init "$RUN_DIR/pids" "$RUN_DIR/status"
for node in "${NODE_LIST[@]}"; do
    [[ "$node" =~ ^[A-Za-z_][A-Za-z0-9_]*$ ]] \
        || tl_die "$TL_EXIT_USAGE" "node '$node': must be a Python module name"
    name=$node
    if ((${#COMPOSED[@]} > 0)) && [[ " ${COMPOSED[*]} " == *" $node "* ]]; then
        # The composed process starts where its first node would.
        [[ "$node" == "${COMPOSED[0]}" ]] || continue
        name=composed
        TL_MEMBERS[composed]="${COMPOSED[*]}"
        command=("$TL_PYTHON" -m tethered_uav_ros.ros.composition)
        for member in "${COMPOSED[@]}"; do
            command+=("$MODULE_PREFIX.$member")
        done
        command+=(--handoff "$(tr ' ' , <<<"$HANDOFF")")
        command+=(--ros-args --params-file "$BASE_CONFIG_FILE" --params-file "$CONFIG_FILE")
    else
        command=("$TL_PYTHON" -m "$MODULE_PREFIX.$node" --ros-args --params-file "$BASE_CONFIG_FILE"
                 --params-file "$CONFIG_FILE")
    fi
    for extra in "${EXTRA_PARAMS[@]}"; do
        command+=(--params-file "$extra")
    done
    [[ "$node" != recorder ]] || command+=(--params-file "$RUN_DIR/recorder.yaml")
    command+=(-r "__ns:=/$NAMESPACE")
    tl_start "$name" "$RUN_DIR/logs/$name.log" "${command[@]}"
done

status=0
tl_supervise "$STOP_TIMEOUT_S" "$RUN_DIR/logs" || status=$?
tl_log "exit status $status (per-node statuses in $RUN_DIR/status)"
exit "$status"
