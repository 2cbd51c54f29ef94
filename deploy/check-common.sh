# Shared by the maintainer checks (check-on-image.sh, check-aarch64.sh); sourced, not run.
# Starts the transcript $log afresh and defines `say` (a line on stdout and in $log) and
# `check NAME COMMAND...` (PASS when the command succeeds, FAIL otherwise; its output goes
# to $log; a failure sets $failed to 1).
: > "$log"
failed=0

say() { echo "$*" | tee -a "$log"; }
check() { # check NAME COMMAND...: PASS when the command succeeds
    local name="$1"; shift
    if "$@" >>"$log" 2>&1; then say "PASS $name"; else say "FAIL $name"; failed=1; fi
}
