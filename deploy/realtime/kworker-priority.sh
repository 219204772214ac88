#!/usr/bin/env bash
# Raise (or restore) the scheduling of the kernel's unbound workqueue threads (kworker/u*).
#
# Serial bytes reach a reading process through the tty layer's flip buffer, which the kernel
# pushes from a kworker thread at normal priority, for a pseudo-terminal (the virtual cart) and
# for a USB serial adapter (the Arduino) alike. On a loaded machine that thread waits its turn
# behind every busy process, and a status frame can reach a SCHED_FIFO actor several ms late
# (measured here: device-side reply p99 7.5 ms, max 28-47 ms under a load of 12; with this
# applied p99 0.43 ms). Real-time setups raise such threads above normal work; this does that,
# for a deployment; `dcmotor up` and `dcmotor actor` do it by themselves as root, at the same
# priority (actor/partition/system.py: KWORKER_PRIORITY), and put it back at exit.
#
#   sudo deploy/realtime/kworker-priority.sh [PRIORITY]        # SCHED_FIFO PRIORITY (default 49: below the loop, 50)
#   sudo deploy/realtime/kworker-priority.sh --watch [PRIORITY] # re-apply every 2 s (new kworkers)
#   sudo deploy/realtime/kworker-priority.sh --restore          # back to SCHED_OTHER
set -euo pipefail
watch=0
if [ "${1:-}" = "--watch" ]; then watch=1; shift; fi
apply() {
  for tid in $(ps -eLo tid=,comm= | awk '$2 ~ /^kworker\/u/ {print $1}'); do
    if [ "$1" = restore ]; then chrt -o -p 0 "$tid" 2>/dev/null || true
    else chrt -f -p "$1" "$tid" 2>/dev/null || true; fi
  done
}
if [ "${1:-}" = "--restore" ]; then apply restore; exit 0; fi
priority="${1:-49}"
apply "$priority"
while [ "$watch" = 1 ]; do sleep 2; apply "$priority"; done
