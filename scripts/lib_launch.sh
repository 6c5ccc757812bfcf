# shellcheck shell=bash
# Shared bash functions of scripts/launch_stack.sh and scripts/record_bag.sh (sourced, not run).
#
# What they provide (docs/launching.md has the user's view):
#   - the venv and the ROS environment (loopback discovery and a fixed default domain unless
#     the caller chose others),
#   - the default node set of a configuration and the message type of each project topic,
#   - a supervisor for background node processes: one log file per node, a PID file, SIGINT
#     forwarded on INT/TERM, escalation to SIGTERM and SIGKILL after a timeout, and an exit
#     status that names the node that failed.
# Only PIDs this shell started are ever signalled; never a process group and never `kill 0`.

#: Used when ROS_DOMAIN_ID is unset: fixed (not random) so that nodes started by hand in
#: another terminal, or on another machine, find the stack without extra settings.
TL_DEFAULT_DOMAIN_ID=42
TL_DEFAULT_NAMESPACE=tether
#: Seconds each escalation stage (SIGINT, then SIGTERM) waits before the next one.
TL_DEFAULT_STOP_TIMEOUT_S=10
TL_FULL_NODE_SET="sim winch_driver gimbal_driver imu_ingest estimator controller mavlink_bridge recorder"

#: Exit statuses of the launchers.
TL_EXIT_OK=0
TL_EXIT_UNCLEAN_STOP=1
TL_EXIT_USAGE=2
TL_EXIT_NODE_DIED=3

# Relative topic name -> message type, for the recorder (every topic of docs/interfaces.md).
# A name outside the table is given as TOPIC:pkg/msg/Type.
declare -gA TL_TOPIC_TYPES=(
    [winch/joint_state]=sensor_msgs/msg/JointState
    [winch/command]=sensor_msgs/msg/JointState
    [gimbal/joint_state]=sensor_msgs/msg/JointState
    [mavlink/imu/raw]=sensor_msgs/msg/Imu
    [mavlink/imu/mag]=sensor_msgs/msg/MagneticField
    [mavlink/armed]=std_msgs/msg/Bool
    [mavlink/mode]=std_msgs/msg/String
    [imu/data]=sensor_msgs/msg/Imu
    [imu/mag]=sensor_msgs/msg/MagneticField
    [platform/odom]=nav_msgs/msg/Odometry
    [platform/accel]=geometry_msgs/msg/AccelStamped
    [tether/state]=sensor_msgs/msg/JointState
    [vehicle/odom]=nav_msgs/msg/Odometry
    [reference/setpoint]=sensor_msgs/msg/JointState
    [reference/trajectory]=trajectory_msgs/msg/JointTrajectory
    [controller/reference]=sensor_msgs/msg/JointState
    [controller/error]=sensor_msgs/msg/JointState
    [controller/compensator]=sensor_msgs/msg/JointState
    [cmd/body_rate_thrust]=geometry_msgs/msg/TwistStamped
    [cmd/wrench]=geometry_msgs/msg/WrenchStamped
    [sim/truth/tether_state]=sensor_msgs/msg/JointState
    [sim/truth/vehicle_odom]=nav_msgs/msg/Odometry
    [sim/truth/wrench]=geometry_msgs/msg/WrenchStamped
    [sim/truth/markers]=visualization_msgs/msg/MarkerArray
    [tether/markers]=visualization_msgs/msg/MarkerArray
    [mavlink/latency]=std_msgs/msg/Float64MultiArray
    [/diagnostics]=diagnostic_msgs/msg/DiagnosticArray
    [mission/phase]=std_msgs/msg/String
    [estimator/health]=diagnostic_msgs/msg/DiagnosticArray
    [sim/truth/contact]=std_msgs/msg/Bool
    [operation/phase]=std_msgs/msg/String
    [operation/landed]=std_msgs/msg/Bool
)
#: Topics whose publishers are latched: recorded transient-local so a late recorder gets them.
TL_LATCHED_TOPICS="mavlink/armed mavlink/mode mission/phase estimator/health"
TL_LATCHED_TOPICS+=" operation/phase operation/landed"
#: The default recording: everything in the table (sorted, so the bag layout is stable).
TL_DEFAULT_RECORD_TOPICS="$(printf '%s\n' "${!TL_TOPIC_TYPES[@]}" | sort | tr '\n' ' ')"

tl_log() { echo "${TL_PROG:-lib_launch}: $*" >&2; }

# tl_restore_signals SCRIPT ARGS...: re-execute the script with SIGINT and SIGTERM at their
# default disposition when it was started with either ignored. A process started as a
# background job of a non-interactive shell, under nohup or by a parent that set SIG_IGN
# inherits SIGINT ignored, and bash can neither trap nor reset a signal ignored at entry, so
# the script could not be stopped with SIGINT. The mask comes from /proc (SigIgn: bit n-1 is
# signal n); after the re-exec it is clear, so this runs once.
tl_restore_signals() {
    local ignored
    ignored=$(awk '/^SigIgn:/ {print $2}' "/proc/$$/status" 2>/dev/null || echo 0)
    # SIGINT = 2, SIGTERM = 15.
    if (((16#${ignored:-0} & ((1 << 1) | (1 << 14))) != 0)); then
        exec env --default-signal=INT,TERM "$BASH" "$@"
    fi
}

tl_die() {
    local status=$1
    shift
    tl_log "error: $*"
    exit "$status"
}

# tl_setup_venv ROOT SKIP: create/refresh the venv with scripts/setup_venv.sh (unless SKIP is
# 1) and put it first on PATH, which is all `source .venv/bin/activate` does for a script.
tl_setup_venv() {
    local root=$1 skip=$2
    if [[ "$skip" != 1 ]]; then
        "$root/scripts/setup_venv.sh"
    fi
    if [[ -z "${TL_PYTHON:-}" ]]; then
        [[ -x "$root/.venv/bin/python" ]] \
            || tl_die "$TL_EXIT_USAGE" "$root/.venv/bin/python missing; run scripts/setup_venv.sh"
        TL_PYTHON="$root/.venv/bin/python"
    fi
    export VIRTUAL_ENV="$root/.venv"
    export PATH="$root/.venv/bin:$PATH"
    # Node output reaches the log files at once (a crash's last lines are not lost).
    export PYTHONUNBUFFERED=1
    export MPLBACKEND="${MPLBACKEND:-Agg}"
}

# tl_ros_env: loopback-only discovery unless the caller chose a range (SUBNET to split the
# stack across machines), and ROS_DOMAIN_ID from the environment or TL_DEFAULT_DOMAIN_ID.
tl_ros_env() {
    export ROS_AUTOMATIC_DISCOVERY_RANGE="${ROS_AUTOMATIC_DISCOVERY_RANGE:-LOCALHOST}"
    case "$ROS_AUTOMATIC_DISCOVERY_RANGE" in
        LOCALHOST | SUBNET | OFF | SYSTEM_DEFAULT) ;;
        *) tl_die "$TL_EXIT_USAGE" "ROS_AUTOMATIC_DISCOVERY_RANGE=$ROS_AUTOMATIC_DISCOVERY_RANGE:" \
            "must be LOCALHOST, SUBNET, OFF or SYSTEM_DEFAULT" ;;
    esac
    export ROS_DOMAIN_ID="${ROS_DOMAIN_ID:-$TL_DEFAULT_DOMAIN_ID}"
    # 0..101 is the range that is safe on Linux with the default DDS port mapping.
    if ! [[ "$ROS_DOMAIN_ID" =~ ^[0-9]+$ ]] || ((10#$ROS_DOMAIN_ID > 101)); then
        tl_die "$TL_EXIT_USAGE" "ROS_DOMAIN_ID=$ROS_DOMAIN_ID: must be an integer in 0..101"
    fi
}

# tl_resolve_config ROOT CONFIG: print the params file of CONFIG (a path, or a name of
# config/<name>.yaml).
tl_resolve_config() {
    local root=$1 config=$2
    if [[ -f "$config" ]]; then
        realpath "$config"
    elif [[ -f "$root/config/$config.yaml" ]]; then
        echo "$root/config/$config.yaml"
    else
        tl_die "$TL_EXIT_USAGE" "config '$config': neither a file nor config/$config.yaml" \
            "(available: $(cd "$root/config" && ls -- *.yaml | sed 's/\.yaml$//' | tr '\n' ' '))"
    fi
}

# tl_default_nodes CONFIG_FILE: the node set of a configuration. Every link type runs the
# full set: with a passive or fixed actuator the winch driver still publishes the length
# (it runs read-only by its own parameter). The planar IMU-only observer uses no gimbal
# encoders, so planar_imu_only omits gimbal_driver.
tl_default_nodes() {
    local base
    base="$(basename "$1" .yaml)"
    case "$base" in
        planar_imu_only*) echo "${TL_FULL_NODE_SET/gimbal_driver /}" ;;
        *) echo "$TL_FULL_NODE_SET" ;;
    esac
}

# tl_config_launch KEY FILE...: the entry KEY of the `/**/launch` block of the stacked params
# files (the last file that has it wins, as for a node's parameter), a list printed as
# space-separated words; empty when no file has it. Keys: `compose` (node names, or
# `separate`: every node in its own process) and `handoff` (topics handed directly from node
# to node inside the composed process, or `none`).
tl_config_launch() {
    "$TL_PYTHON" - "$@" <<'LAUNCH_PY'
import sys

import yaml

key, value = sys.argv[1], ''
for path in sys.argv[2:]:
    with open(path, encoding='utf-8') as stream:
        document = yaml.safe_load(stream) or {}
    block = (document.get('/**/launch') or {}).get('ros__parameters') or {}
    if key in block:
        value = block[key]
print(' '.join(value) if isinstance(value, list) else str(value))
LAUNCH_PY
}

# tl_write_recorder_params FILE NODE_FQN BAG_PATH TOPIC...: the recorder node's params file.
# A TOPIC is a name of TL_TOPIC_TYPES or TOPIC:pkg/msg/Type. The block is keyed by the fully
# qualified node name because a bare `recorder:` key does not match a namespaced node.
tl_write_recorder_params() {
    local file=$1 fqn=$2 bag=$3
    shift 3
    local topics=() types=() overrides=() entry topic type
    for entry in "$@"; do
        if [[ "$entry" == *:*/msg/* ]]; then
            topic="${entry%%:*}"
            type="${entry#*:}"
        else
            topic="$entry"
            type="${TL_TOPIC_TYPES[$entry]:-}"
            [[ -n "$type" ]] || tl_die "$TL_EXIT_USAGE" "topic '$entry' has no default type;" \
                "write it as $entry:pkg/msg/Type (known: $TL_DEFAULT_RECORD_TOPICS)"
        fi
        topics+=("'$topic'")
        types+=("'$type'")
        if [[ " $TL_LATCHED_TOPICS " == *" $topic "* ]]; then
            overrides+=("'$topic=latched'")
        fi
    done
    ((${#topics[@]} > 0)) || tl_die "$TL_EXIT_USAGE" "nothing to record: no topics given"
    local IFS=,
    {
        echo "# Written by ${TL_PROG:-lib_launch} for this run."
        echo "$fqn:"
        echo "  ros__parameters:"
        echo "    bag_path: '$bag'"
        echo "    topics: [${topics[*]}]"
        echo "    types: [${types[*]}]"
        # An empty YAML list has no element type for the params parser: omit the key instead.
        if ((${#overrides[@]} > 0)); then
            echo "    qos_overrides: [${overrides[*]}]"
        fi
    } >"$file"
}

# ------------------------------------------------------------------------------------------
# Supervisor
# ------------------------------------------------------------------------------------------

TL_NAMES=()
TL_PIDS=()
declare -gA TL_STATUS=()
#: Per node: its command (for a restart), its log, its current PID, its restarts so far.
declare -gA TL_COMMAND=() TL_LOG=() TL_CURRENT=() TL_RESTARTED=()
#: Per process that runs several nodes (the composed one): the names of its nodes.
declare -gA TL_MEMBERS=()
#: Restarts allowed per node after it exits on its own (0: fail-stop), and the delay [s].
TL_MAX_RESTARTS=${TL_MAX_RESTARTS:-0}
TL_RESTART_DELAY_S=${TL_RESTART_DELAY_S:-1}
#: Exit status after which a restart cannot help: invalid parameters (ros/process.py).
TL_EXIT_INVALID_PARAMETER=2
TL_RUNNING=()
TL_STOP_SIGNAL=""
TL_PID_FILE=""
TL_STATUS_FILE=""

# tl_supervisor_init PID_FILE STATUS_FILE: job control gives every node its own process group
# and, unlike plain `&` in a script, does not start it with SIGINT ignored; a terminal Ctrl-C
# therefore reaches only this shell, which forwards exactly one SIGINT to each node.
tl_supervisor_init() {
    TL_PID_FILE=$1
    TL_STATUS_FILE=$2
    : >"$TL_PID_FILE"
    : >"$TL_STATUS_FILE"
    set -m
    trap 'TL_STOP_SIGNAL=INT' INT
    trap 'TL_STOP_SIGNAL=TERM' TERM
}

# tl_start NAME LOG COMMAND...: start COMMAND in the background, output to LOG. The pids file
# gets `NAME PID` and, for a process that runs several nodes (TL_MEMBERS[NAME]), their names
# after it: `composed PID imu_ingest estimator controller`.
tl_start() {
    local name=$1 log=$2
    shift 2
    # env resets SIGINT and SIGTERM to their defaults (tl_restore_signals already did for this
    # shell; this keeps a node safe from what it would otherwise inherit). env execs, so $! is
    # the node's own PID.
    if [[ "${TL_LOG_APPEND:-0}" == 1 ]]; then
        env --default-signal=INT,TERM "$@" >>"$log" 2>&1 </dev/null &
    else
        env --default-signal=INT,TERM "$@" >"$log" 2>&1 </dev/null &
    fi
    local pid=$!
    TL_NAMES+=("$name")
    TL_PIDS+=("$pid")
    TL_COMMAND[$name]="$(printf '%q ' "$@")"
    TL_LOG[$name]=$log
    TL_CURRENT[$name]=$pid
    echo "$name $pid${TL_MEMBERS[$name]:+ ${TL_MEMBERS[$name]}}" >>"$TL_PID_FILE"
    tl_log "started $name (pid $pid, log $log)"
}

# tl_restart NAME: start NAME's command again (its log goes on; the pids file gets the new
# PID on a line of its own, and the last line of a name is the current one).
tl_restart() {
    local name=$1 command
    TL_RESTARTED[$name]=$((${TL_RESTARTED[$name]:-0} + 1))
    eval "command=(${TL_COMMAND[$name]})"
    echo "--- ${TL_PROG:-lib_launch}: restart ${TL_RESTARTED[$name]}/$TL_MAX_RESTARTS" \
        >>"${TL_LOG[$name]}"
    TL_LOG_APPEND=1 tl_start "$name" "${TL_LOG[$name]}" "${command[@]}"
}

tl_name_of() {
    local i
    for i in "${!TL_PIDS[@]}"; do
        if [[ "${TL_PIDS[$i]}" == "$1" ]]; then
            echo "${TL_NAMES[$i]}"
            return
        fi
    done
}

# tl_collect PID STATUS: remember a node's exit status (also in the status file).
tl_collect() {
    TL_STATUS[$1]=$2
    echo "$(tl_name_of "$1") $1 $2" >>"$TL_STATUS_FILE"
}

# tl_reap: set TL_RUNNING to the PIDs still running and collect those that have exited (bash
# reaps its children itself and keeps their statuses for `wait PID`). Must run in the
# supervising shell itself, not in a $(...) subshell, so that the statuses stick.
tl_reap() {
    local pid status
    TL_RUNNING=()
    for pid in "${TL_PIDS[@]}"; do
        [[ -z "${TL_STATUS[$pid]:-}" ]] || continue
        if kill -0 "$pid" 2>/dev/null; then
            TL_RUNNING+=("$pid")
        else
            status=0
            wait "$pid" 2>/dev/null || status=$?
            tl_collect "$pid" "$status"
        fi
    done
}

# tl_signal_running SIGNAL: send SIGNAL to every node still running.
tl_signal_running() {
    local pid
    tl_reap
    for pid in "${TL_RUNNING[@]}"; do
        tl_log "sending SIG$1 to $(tl_name_of "$pid") (pid $pid)"
        kill -s "$1" "$pid" 2>/dev/null || true
    done
}

tl_now_us() { echo "${EPOCHREALTIME/./}"; }

# tl_wait_all TIMEOUT_S: wait until no node runs or TIMEOUT_S passed; return 1 on timeout.
tl_wait_all() {
    local deadline_us
    deadline_us=$(($(tl_now_us) + ${1%.*} * 1000000))
    while tl_reap && ((${#TL_RUNNING[@]} > 0)); do
        (($(tl_now_us) < deadline_us)) || return 1
        sleep 0.05
    done
}

# tl_stop_all TIMEOUT_S: SIGINT, then SIGTERM, then SIGKILL, each stage TIMEOUT_S apart.
tl_stop_all() {
    local timeout=$1
    # A second Ctrl-C during the stop must not abort the escalation half-way.
    trap '' INT TERM
    tl_signal_running INT
    tl_wait_all "$timeout" && return
    tl_log "nodes still running ${timeout} s after SIGINT: escalating to SIGTERM"
    tl_signal_running TERM
    tl_wait_all "$timeout" && return
    tl_log "nodes still running ${timeout} s after SIGTERM: escalating to SIGKILL"
    tl_signal_running KILL
    tl_wait_all "$timeout" || tl_log "nodes survived SIGKILL: ${TL_RUNNING[*]}"
}

# tl_log_tail NAME LOG: the last lines of a node's log, indented, for the error report.
tl_log_tail() {
    tl_log "last lines of $1's log ($2):"
    tail -n "${TL_LOG_TAIL_LINES:-20}" "$2" 2>/dev/null | sed 's/^/    /' >&2 || true
}

# tl_supervise TIMEOUT_S LOG_DIR: block until a stop is requested (INT/TERM) or a node exits
# on its own, stop the others and return the launcher's exit status:
#   0 every node exited 0 after a requested stop; 1 some node did not (named);
#   3 a node exited on its own first (named, with its status and log tail).
tl_supervise() {
    local timeout=$1 log_dir=$2 who status first_pid="" first_status="" name
    while [[ -z "$TL_STOP_SIGNAL" ]]; do
        tl_reap
        ((${#TL_RUNNING[@]} > 0)) || break
        who=""
        status=0
        # A trapped INT/TERM interrupts `wait` at once (status > 128, `who` unset).
        wait -n -p who "${TL_RUNNING[@]}" || status=$?
        if [[ -n "${who:-}" && -z "$TL_STOP_SIGNAL" ]]; then
            tl_collect "$who" "$status"
            name="$(tl_name_of "$who")"
            # On a vehicle (--restart N): a crashed node is restarted a bounded number of
            # times; invalid parameters cannot be cured by a restart.
            if ((${TL_RESTARTED[$name]:-0} < TL_MAX_RESTARTS)) \
                && [[ $status != "$TL_EXIT_INVALID_PARAMETER" ]]; then
                tl_log "node $name (pid $who) exited on its own with status $status;" \
                    "restarting it in $TL_RESTART_DELAY_S s" \
                    "($((${TL_RESTARTED[$name]:-0} + 1))/$TL_MAX_RESTARTS)"
                tl_log_tail "$name" "$log_dir/$name.log"
                sleep "$TL_RESTART_DELAY_S"
                [[ -n "$TL_STOP_SIGNAL" ]] || tl_restart "$name"
                continue
            fi
            first_pid=$who
            first_status=$status
            break
        elif [[ -n "${who:-}" ]]; then
            tl_collect "$who" "$status"
        fi
    done

    if [[ -n "$first_pid" ]]; then
        name="$(tl_name_of "$first_pid")"
        local restarts=""
        ((TL_MAX_RESTARTS == 0)) || restarts=" after ${TL_RESTARTED[$name]:-0} restart(s)"
        tl_log "node $name (pid $first_pid) exited on its own with status $first_status$restarts;" \
            "stopping the others"
        tl_log_tail "$name" "$log_dir/$name.log"
        tl_stop_all "$timeout"
        tl_log "FAILED: node $name died first (status $first_status$restarts)"
        return "$TL_EXIT_NODE_DIED"
    fi

    tl_log "SIG${TL_STOP_SIGNAL:-INT} received: stopping ${#TL_CURRENT[@]} nodes"
    tl_stop_all "$timeout"
    local pid bad=()
    # The current process of each node decides (a restarted node's crash was reported).
    for name in "${!TL_CURRENT[@]}"; do
        pid=${TL_CURRENT[$name]}
        [[ "${TL_STATUS[$pid]:-unknown}" == 0 ]] \
            || bad+=("$name (status ${TL_STATUS[$pid]:-unknown})")
    done
    if ((${#bad[@]} > 0)); then
        tl_log "FAILED: nodes that did not exit cleanly after the stop: ${bad[*]}"
        return "$TL_EXIT_UNCLEAN_STOP"
    fi
    local restarted=""
    for name in "${!TL_RESTARTED[@]}"; do
        restarted+=" $name x${TL_RESTARTED[$name]}"
    done
    [[ -z "$restarted" ]] || tl_log "restarted during the run:$restarted"
    tl_log "all nodes exited cleanly"
    return "$TL_EXIT_OK"
}
