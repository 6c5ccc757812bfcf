#!/usr/bin/env bash
# Record topics of a running stack to a rosbag2 bag (MCAP) with the recorder node.
#
# usage: scripts/record_bag.sh OUT_DIR [--ns NAME] [--timeout S] [--no-setup] [TOPIC...]
#
#   OUT_DIR      the bag folder to create (must not exist yet); the recorder's params file and
#                log are written next to it as OUT_DIR.recorder.yaml and OUT_DIR.log.
#   --ns NAME    namespace the relative topic names resolve in (default: tether).
#   --timeout S  seconds (integer) of each stop stage, SIGINT then SIGTERM then SIGKILL
#                (default: 10).
#   --no-setup   do not run scripts/setup_venv.sh (the venv must exist).
#   TOPIC        a project topic (its type comes from the table in scripts/lib_launch.sh) or
#                TOPIC:pkg/msg/Type for any other; default: every project topic.
#
# Runs until Ctrl-C / SIGTERM, then stops the recorder with SIGINT so it closes the bag.
# Exit status: 0 the bag was closed cleanly; 1 the recorder needed escalation or failed at the
# stop; 2 usage error; 3 the recorder exited on its own (e.g. invalid topic type; log shown).
# Environment: as scripts/launch_stack.sh (ROS_DOMAIN_ID default 42, LOCALHOST discovery).
set -euo pipefail

ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
TL_PROG=record_bag
# shellcheck source=scripts/lib_launch.sh
source "$ROOT/scripts/lib_launch.sh"
tl_restore_signals "${BASH_SOURCE[0]}" "$@"

if [[ $# -eq 0 || "$1" == -h || "$1" == --help ]]; then
    sed -n '2,/^set -euo/p' "${BASH_SOURCE[0]}" | sed '$d' | sed 's/^# \{0,1\}//'
    [[ $# -eq 0 ]] && exit "$TL_EXIT_USAGE"
    exit 0
fi

OUT_DIR=$1
shift
NAMESPACE=$TL_DEFAULT_NAMESPACE
STOP_TIMEOUT_S=$TL_DEFAULT_STOP_TIMEOUT_S
SKIP_SETUP=0
TOPICS=()
while [[ $# -gt 0 ]]; do
    case "$1" in
        --ns) [[ $# -ge 2 ]] || tl_die "$TL_EXIT_USAGE" "--ns needs a value"
            NAMESPACE="${2#/}"; shift 2 ;;
        --timeout) [[ $# -ge 2 ]] || tl_die "$TL_EXIT_USAGE" "--timeout needs a value"
            STOP_TIMEOUT_S=$2; shift 2 ;;
        --no-setup) SKIP_SETUP=1; shift ;;
        -*) tl_die "$TL_EXIT_USAGE" "unknown option '$1' (see --help)" ;;
        *) TOPICS+=("$1"); shift ;;
    esac
done
[[ "$STOP_TIMEOUT_S" =~ ^[1-9][0-9]*$ ]] \
    || tl_die "$TL_EXIT_USAGE" "--timeout $STOP_TIMEOUT_S: must be a whole number of seconds >= 1"
[[ ! -e "$OUT_DIR" ]] || tl_die "$TL_EXIT_USAGE" "$OUT_DIR exists; a bag is never overwritten"
((${#TOPICS[@]} > 0)) || read -r -a TOPICS <<<"$TL_DEFAULT_RECORD_TOPICS"

mkdir -p "$(dirname "$OUT_DIR")"
OUT_DIR="$(realpath -m "$OUT_DIR")"
PARAMS="$OUT_DIR.recorder.yaml"
LOG_DIR="$(dirname "$OUT_DIR")"
LOG_NAME="$(basename "$OUT_DIR")"

tl_setup_venv "$ROOT" "$SKIP_SETUP"
tl_ros_env
tl_write_recorder_params "$PARAMS" "/$NAMESPACE/recorder" "$OUT_DIR" "${TOPICS[@]}"
tl_log "recording ${#TOPICS[@]} topics in /$NAMESPACE to $OUT_DIR" \
    "(ROS_DOMAIN_ID=$ROS_DOMAIN_ID); Ctrl-C to stop"

tl_supervisor_init "$OUT_DIR.pids" "$OUT_DIR.status"
# The node is named after the bag's log so that tl_supervise finds OUT_DIR.log.
tl_start "$LOG_NAME" "$LOG_DIR/$LOG_NAME.log" "$TL_PYTHON" -m tethered_uav_ros.nodes.recorder \
    --ros-args --params-file "$PARAMS" -r "__ns:=/$NAMESPACE"
status=0
tl_supervise "$STOP_TIMEOUT_S" "$LOG_DIR" || status=$?
exit "$status"
