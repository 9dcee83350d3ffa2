# shellcheck shell=bash
# flexarm_setup MODULE [ARGS...]: scripts/setup for a command that then runs
# `python -m MODULE ARGS...` (source this file; it defines the function only).
#
# When the setup is finished this is just scripts/setup (well under a second). On first use
# (fresh clone, or a setup that never got to the end) the arguments and input files are checked
# BEFORE the minutes of pip and colcon: `scripts/setup --check-env` makes the venv and names an
# interpreter with PyYAML (seconds), then MODULE's own main runs in check mode on it
# (flexarm_tools/precheck.py). Bad input stops the command there: its one line, exit code 2,
# nothing else installed. `--help` is answered there too. The caller's FLEXARM_SETUP_QUIET
# applies to the full setup (the check's stage is always quiet).

flexarm_setup() {
    local root module="$1" rc=0
    shift
    root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
    if ! flexarm_setup_finished "$root"; then
        # quiet: seconds, and bad input must stay one line even for scripts/demo
        local py
        py="$(FLEXARM_SETUP_QUIET=1 bash "$root/scripts/setup" --check-env)" || exit $?
        # the sources, not the (not yet built) install space; no caller's PYTHONPATH
        env -u PYTHONHOME \
            PYTHONPATH="$root/flexarm_msgs_cfg:$root/flexarm_plant:$root/flexarm_controller:$root/flexarm_tools" \
            NUMBA_CACHE_DIR="${NUMBA_CACHE_DIR:-$root/.venv/numba_cache}" MPLBACKEND=Agg \
            "$py" -s -m flexarm_tools.precheck "$module" "$@" || rc=$?
        case "$rc" in
            0) ;;              # passed (or not judged here): set up, then the real run decides
            3) exit 0 ;;       # the command is done already (--help)
            *) exit "$rc" ;;   # bad input (2), interrupted (130)
        esac
    fi
    bash "$root/scripts/setup"
}

# flexarm_setup_finished ROOT: true when scripts/setup got to its end once for this checkout
# (the stamps it writes last; a stale or broken part is still repaired by scripts/setup itself).
flexarm_setup_finished() {
    local venv="$1/.venv"
    [[ -x "$venv/bin/python" && -f "$venv/.flexarm-requirements.sha256" &&
       -f "$venv/.flexarm-colcon.sha256" && "$(cat "$venv/.flexarm-root" 2>/dev/null)" == "$1" ]]
}
