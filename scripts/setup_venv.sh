#!/usr/bin/env bash
# Create (or reuse) the project's virtual environment at <repo>/.venv, install the pinned
# requirements into it when requirements.txt changed since the last successful install, and
# install tethered_uav_ros itself in editable mode so `import tethered_uav_ros` and the
# console scripts work. Idempotent: a second run with nothing changed takes about a second.
#
# Environment: PYTHON selects the interpreter used to create the venv (default python3.11,
# then python3); it must be CPython 3.11 because the ROS 2 Jazzy wheels are built for cp311.
set -euo pipefail

ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
VENV="$ROOT/.venv"
REQUIREMENTS="$ROOT/requirements.txt"
REQ_STAMP="$VENV/.requirements.sha256"
# The editable install depends on setup.py/setup.cfg (entry points, packages), not on
# requirements.txt, so it has its own stamp.
PKG_STAMP="$VENV/.package.sha256"

log() { echo "setup_venv: $*" >&2; }

pick_python() {
    if [[ -n "${PYTHON:-}" ]]; then
        echo "$PYTHON"
    elif command -v python3.11 >/dev/null 2>&1; then
        echo python3.11
    else
        echo python3
    fi
}

if [[ ! -x "$VENV/bin/python" ]]; then
    BASE_PYTHON="$(pick_python)"
    if ! "$BASE_PYTHON" -c 'import sys; sys.exit(sys.version_info[:2] != (3, 11))'; then
        log "error: $BASE_PYTHON is $("$BASE_PYTHON" --version 2>&1), but Python 3.11 is" \
            "required (the ROS 2 Jazzy wheels are cp311); set PYTHON=/path/to/python3.11"
        exit 1
    fi
    log "creating $VENV with $BASE_PYTHON"
    "$BASE_PYTHON" -m venv "$VENV"
fi

PY="$VENV/bin/python"

req_hash="$(sha256sum "$REQUIREMENTS" | cut -d' ' -f1)"
if [[ -f "$REQ_STAMP" && "$(cat "$REQ_STAMP")" == "$req_hash" ]]; then
    log "requirements unchanged since the last install (stamp $REQ_STAMP)"
else
    log "installing requirements.txt into $VENV (this takes a few minutes on a new venv)"
    "$PY" -m pip install --quiet --disable-pip-version-check -r "$REQUIREMENTS"
    echo "$req_hash" >"$REQ_STAMP"
    # New requirements may have replaced setuptools: redo the editable install too.
    rm -f "$PKG_STAMP"
fi

pkg_hash="$(cat "$ROOT/setup.py" "$ROOT/setup.cfg" "$ROOT/package.xml" | sha256sum | cut -d' ' -f1)"
if [[ -f "$PKG_STAMP" && "$(cat "$PKG_STAMP")" == "$pkg_hash" ]] \
    && "$PY" -c 'import tethered_uav_ros' >/dev/null 2>&1; then
    log "tethered_uav_ros already installed in editable mode"
else
    log "installing tethered_uav_ros in editable mode"
    # --no-build-isolation uses the venv's setuptools and wheel, so this step needs no index
    # access. --use-pep517 forces a PEP 660 editable wheel: pip's legacy `setup.py develop`
    # would honour setup.cfg's [develop] script_dir and hide the console scripts in
    # .venv/lib/tethered_uav_ros instead of .venv/bin.
    "$PY" -m pip install --quiet --disable-pip-version-check --no-deps --no-build-isolation \
        --use-pep517 -e "$ROOT"
    "$PY" -c 'import tethered_uav_ros' || {
        log "error: tethered_uav_ros is not importable after the editable install"
        exit 1
    }
    echo "$pkg_hash" >"$PKG_STAMP"
fi

log "ready: $PY"

# The generated C code of the real-time kernels (tethered_uav_ros/core/codegen.py): compiled
# into the user's cache once per change of the sources that define the kernels, so a first
# flight does not wait for the compiler. Optional: without a C compiler the kernels run
# interpreted (the controller and the estimator report which backend they use), so a
# failure here is reported and the setup goes on.
CODEGEN_STAMP="$VENV/.codegen.sha256"
codegen_hash="$( (echo "$req_hash ${TETHERED_UAV_ROS_CODEGEN_CACHE:-} ${TETHERED_UAV_ROS_CC:-}"
                  cat "$ROOT"/tethered_uav_ros/core/{codegen,symbolic,trajectories}.py \
                      "$ROOT"/tethered_uav_ros/control/{extended_model,dfl}.py \
                      "$ROOT"/tethered_uav_ros/estimation/hgo.py) | sha256sum | cut -d' ' -f1)"
if [[ "${TETHERED_UAV_ROS_CODEGEN:-auto}" != off \
      && ! ( -f "$CODEGEN_STAMP" && "$(cat "$CODEGEN_STAMP")" == "$codegen_hash" ) ]]; then
    log "building the generated C code of the controllers and observers (once per change)"
    if "$PY" -m tethered_uav_ros.core.codegen >"$VENV/codegen.log" 2>&1; then
        echo "$codegen_hash" >"$CODEGEN_STAMP"
        log "$(tail -n 1 "$VENV/codegen.log")"
    else
        log "warning: building the generated code failed (see $VENV/codegen.log); the" \
            "kernels will be built at first use or run interpreted"
    fi
fi
