# Runs independent jobs of the experiment scripts a few at a time (sourced by ablation.sh,
# sweep_ps.sh and reproduce_table.sh). The training step is mostly serial on a few cores,
# so two runs side by side train about 1.6x the samples per hour of one
# (docs/performance.md, "Two runs at once").
#
#   jobs_max=2
#   job <log file> <command>...   # in the background once fewer than jobs_max run
#   jobs_wait                     # all of them; fails when any failed, naming its log
#
# With jobs_max=1 a job runs in the foreground with its output on the terminal.

jobs_max=${jobs_max:-1}
jobs_failed=()
declare -A jobs_log=()

job() {
    local log="$1"
    shift
    if [[ "$jobs_max" -le 1 ]]; then
        "$@"
        return
    fi
    while [[ $(jobs -rp | wc -l) -ge "$jobs_max" ]]; do
        jobs_reap_one || break
    done
    mkdir -p "$(dirname "$log")"
    echo "started: $* (output in $log)" >&2
    # Appended: a resumed run keeps the output of its earlier attempts.
    echo "=== $(date -u '+%Y-%m-%d %H:%M:%S') $*" >> "$log"
    "$@" >> "$log" 2>&1 &
    jobs_log[$!]="$log"
}

# Waits for the next job to end and records a failure; fails when no job is left.
jobs_reap_one() {
    local pid="" status=0
    wait -n -p pid || status=$?
    [[ -z "${pid:-}" ]] && return 1
    if [[ "$status" -ne 0 ]]; then
        jobs_failed+=("${jobs_log[$pid]:-job $pid} (exit $status)")
    fi
}

jobs_wait() {
    while jobs_reap_one; do :; done
    if [[ ${#jobs_failed[@]} -gt 0 ]]; then
        printf 'failed: %s\n' "${jobs_failed[@]}" >&2
        return 1
    fi
}
