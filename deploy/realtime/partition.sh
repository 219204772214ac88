#!/usr/bin/env bash
# Give the control loop a core of its own on the cart's computer, and put it all back.
#
# Every tty's received bytes (a USB serial Arduino's, a pty's) reach their reader through a
# worker of the kernel's unbound workqueue; under load that worker, not the loop, sets the
# tail of the reply times. This puts the unbound workqueue on the control CPU(s), where only the
# SCHED_FIFO loop (dcmotor actor --partition CPUS) runs, and, with --isolate, keeps every
# systemd slice but dcmotor-rt.slice (the actor's, see dcmotor-actor.service) off it. Run as
# root without it, `dcmotor up` and `dcmotor actor` raise the workqueue's threads instead and
# leave the workqueue on every CPU; with it applied they keep it, and leave its threads at normal
# priority (actor/partition/; raised beside a confined workqueue, a tty's work waits behind its
# long items: tests/bench/RESULTS.md, actor_timing).
#
#   sudo deploy/realtime/partition.sh apply CPUS [--isolate]   # e.g. apply 1 on a 2-core PC
#   sudo deploy/realtime/partition.sh restore                  # as it was before apply
#   deploy/realtime/partition.sh show
#
# The settings before `apply` are kept in /run/dcmotor-rl/ (gone at reboot, as the settings are);
# the dcmotor-partition unit runs apply at start and restore at stop. At boot the workqueue can
# be set instead with the kernel parameter workqueue.unbound_cpus=CPUS (Linux 6.6+).
set -euo pipefail
WQ=/sys/devices/virtual/workqueue/cpumask
STATE=/run/dcmotor-rl
SLICES="system.slice user.slice init.scope"

cpus_of() {  # "0-2,5" -> "0 1 2 5"
  local part lo hi out=""
  IFS=, read -ra parts <<< "$1"
  for part in "${parts[@]}"; do
    lo=${part%-*}; hi=${part#*-}
    [[ "$lo" =~ ^[0-9]+$ && "$hi" =~ ^[0-9]+$ && "$lo" -le "$hi" ]] || { echo "partition.sh: '$1' is not a CPU list (e.g. 1 or 2-3)" >&2; exit 2; }
    out+=" $(seq -s ' ' "$lo" "$hi")"
  done
  echo $out
}
mask_of() { local mask=0 cpu; for cpu in $1; do mask=$((mask | (1 << cpu))); done; printf '%x\n' "$mask"; }
list_of() { echo "$1" | tr ' ' '\n' | sort -n | paste -sd, -; }

case "${1:-}" in
  apply)
    control=$(cpus_of "${2:?usage: partition.sh apply CPUS [--isolate]}")
    online=$(cpus_of "$(cat /sys/devices/system/cpu/online)")
    for cpu in $control; do
      [[ " $online " == *" $cpu "* ]] || { echo "partition.sh: CPU $cpu does not exist here (online: $online)" >&2; exit 2; }
    done
    rest=$(for cpu in $online; do [[ " $control " == *" $cpu "* ]] || echo "$cpu"; done | paste -sd' ' -)
    [ -n "$rest" ] || { echo "partition.sh: that leaves no CPU for the rest" >&2; exit 2; }
    mkdir -p "$STATE"
    [ -e "$STATE/workqueue-cpumask" ] || cat "$WQ" > "$STATE/workqueue-cpumask"
    mask_of "$control" > "$WQ"
    echo "unbound workqueue on CPU(s) $(list_of "$control") (was $(cat "$STATE/workqueue-cpumask"))"
    if [ "${3:-}" = "--isolate" ]; then
      for slice in $SLICES; do
        systemctl set-property --runtime "$slice" AllowedCPUs="$(list_of "$rest")"
      done
      touch "$STATE/isolated"
      echo "$SLICES on CPU(s) $(list_of "$rest")"
    fi
    ;;
  restore)
    if [ -e "$STATE/workqueue-cpumask" ]; then
      cat "$STATE/workqueue-cpumask" > "$WQ" && rm -f "$STATE/workqueue-cpumask"
      echo "unbound workqueue back on mask $(cat "$WQ")"
    fi
    if [ -e "$STATE/isolated" ]; then
      for slice in $SLICES; do systemctl set-property --runtime "$slice" AllowedCPUs= || true; done
      rm -f "$STATE/isolated"
      echo "$SLICES back on every CPU"
    fi
    ;;
  show)
    echo "unbound workqueue mask: $(cat "$WQ") (online CPUs: $(cat /sys/devices/system/cpu/online))"
    ;;
  *)
    echo "usage: partition.sh apply CPUS [--isolate] | restore | show" >&2; exit 2 ;;
esac
